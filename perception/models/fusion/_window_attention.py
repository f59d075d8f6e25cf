"""V2X-ViT's multi-scale window attention (MSwin, OpenCOOD's PyramidWindowAttention with 'split_attn').

Each agent's map is cut into non-overlapping windows of several sizes; inside a window the cells attend to
each other with a learned relative-position bias. The branches are merged by split attention: per agent, a
softmax over branches of weights computed from the branches' global average.

Maps need not be multiples of the window sizes: each branch pads at the bottom and right and masks the
padding, so a cell outside ``valid`` is never a key and never enters the average.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["WindowAttention", "SplitAttention", "PyramidWindowAttention"]


def relative_position_index(window: int) -> torch.Tensor:
    """(window^2, window^2, 2) indices into a (2 window - 1)^2 table: the offset of token j from token i."""
    rows, cols = torch.meshgrid(torch.arange(window), torch.arange(window), indexing="ij")
    cells = torch.stack([rows.flatten(), cols.flatten()], dim=1)
    return cells[None, :, :] - cells[:, None, :] + window - 1


class WindowAttention(nn.Module):
    """Multi-head self-attention inside ``window`` x ``window`` windows, per agent, with relative bias."""

    def __init__(self, dim: int, heads: int, dim_head: int, window: int, dropout: float):
        super().__init__()
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.heads, self.dim_head, self.window = heads, dim_head, window
        self.to_qkv = nn.Linear(dim, 3 * heads * dim_head, bias=False)
        self.position_bias = nn.Parameter(torch.randn(2 * window - 1, 2 * window - 1))
        self.register_buffer("position_index", relative_position_index(window), persistent=False)
        self.to_out = nn.Sequential(nn.Linear(heads * dim_head, dim), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """x (B, L, H, W, C), valid (B, L, H, W) bool -> (B, L, H, W, C)."""
        b, n, h, w, _ = x.shape
        s, m, d = self.window, self.heads, self.dim_head
        ph, pw = -h % s, -w % s
        qkv = F.pad(self.to_qkv(x), (0, 0, 0, pw, 0, ph))
        keys_valid = F.pad(valid, (0, pw, 0, ph), value=False)
        nh, nw = (h + ph) // s, (w + pw) // s
        # (B, L, nh, s, nw, s, 3, M, d) -> (3, B * L * nh * nw, M, s * s, d)
        qkv = qkv.view(b, n, nh, s, nw, s, 3, m, d).permute(6, 0, 1, 2, 4, 7, 3, 5, 8)
        q, k, v = qkv.reshape(3, b * n * nh * nw, m, s * s, d)
        keys_valid = keys_valid.view(b, n, nh, s, nw, s).permute(0, 1, 2, 4, 3, 5).reshape(-1, 1, 1, s * s)
        bias = self.position_bias[self.position_index[..., 0], self.position_index[..., 1]]
        blocked = torch.finfo(x.dtype).min / 2  # finite, so that a window with no valid key gives no NaN
        attn_mask = bias.to(x.dtype).masked_fill(~keys_valid, blocked)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)  # (N, M, s * s, d)
        out = out.view(b, n, nh, nw, m, s, s, d).permute(0, 1, 2, 5, 3, 6, 4, 7)
        out = out.reshape(b, n, nh * s, nw * s, m * d)[:, :, :h, :w]
        return self.to_out(out)


class SplitAttention(nn.Module):
    """Merge branch outputs (B, L, H, W, C) by per-agent, per-channel softmax weights over the branches."""

    def __init__(self, dim: int, branches: int):
        super().__init__()
        self.branches = branches
        self.fc1 = nn.Linear(dim, dim, bias=False)
        self.norm = nn.LayerNorm(dim)
        self.fc2 = nn.Linear(dim, branches * dim, bias=False)

    def forward(self, outputs: list[torch.Tensor], valid: torch.Tensor) -> torch.Tensor:
        """Branch outputs, each (B, L, H, W, C), and valid (B, L, H, W) -> (B, L, H, W, C)."""
        if len(outputs) != self.branches:
            raise ValueError(f"expected {self.branches} branch outputs, got {len(outputs)}")
        b, n, _, _, c = outputs[0].shape
        weight = valid.flatten(2).to(outputs[0].dtype)  # (B, L, HW)
        # mean of the branches' sum over each agent's valid cells: (B, L, C)
        pooled = sum(torch.einsum("blp,blpc->blc", weight, out.flatten(2, 3)) for out in outputs)
        pooled = pooled / weight.sum(dim=2, keepdim=True).clamp_min(1.0)
        gates = self.fc2(torch.relu(self.norm(self.fc1(pooled)))).view(b, n, self.branches, c).softmax(dim=2)
        merged = outputs[0] * gates[:, :, 0, None, None]
        for i in range(1, self.branches):
            merged = merged.addcmul(outputs[i], gates[:, :, i, None, None])
        return merged


class PyramidWindowAttention(nn.Module):
    """One :class:`WindowAttention` per window size, merged by :class:`SplitAttention`."""

    def __init__(self, dim: int, heads: tuple[int, ...], dim_heads: tuple[int, ...], windows: tuple[int, ...],
                 dropout: float):
        super().__init__()
        if not len(heads) == len(dim_heads) == len(windows) or not windows:
            raise ValueError(f"heads {heads}, dim_heads {dim_heads} and windows {windows} must be non-empty "
                             f"and of equal length")
        self.branches = nn.ModuleList(WindowAttention(dim, m, d, s, dropout)
                                      for m, d, s in zip(heads, dim_heads, windows, strict=True))
        self.merge = SplitAttention(dim, len(windows))

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """x (B, L, H, W, C), valid (B, L, H, W) bool -> (B, L, H, W, C)."""
        return self.merge([branch(x, valid) for branch in self.branches], valid)
