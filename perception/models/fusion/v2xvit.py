"""V2X-ViT (Xu et al., ECCV 2022) as OpenCOOD builds it (point_pillar_transformer / v2xvit_basic): a
delay-aware positional encoding, then ``depth`` encoder layers of heterogeneous multi-agent attention,
multi-scale window attention and a feed-forward block, each pre-normed and residual; the receiver's slot of
the last layer is the fused map.

The maps arrive already in the receiver's grid, so V2X-ViT's spatial-temporal correction (STTF) has nothing
left to warp; the per-cell mask plays the part of its rotated RoI mask (and of the padding mask).

Differences from OpenCOOD:
- OpenCOOD masks only the keys of the agent attention. Here a cell outside a vehicle's mask (or padding
  added for the windows) is also never a key of that vehicle's window attention nor part of its split-
  attention average, and its features are zeroed on entry. With full masks and maps that are multiples of
  the windows this is OpenCOOD's computation.
- The sinusoid table of the delay encoding is a fixed buffer, as the paper describes it and OpenCOOD means it
  (OpenCOOD sets ``requires_grad`` on the Embedding module, which does not freeze its weight).
- OpenCOOD's ``prior_feed`` Linear(C + 3, C) is never called, so it is not built.
The last two are the 92,160 parameters between OpenCOOD's literal module (13.54 M in the full detector) and
the 13.45 M of the paper's Table 1.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from perception.models.fusion._agent_attention import HeterogeneousAgentAttention
from perception.models.fusion._inputs import check_fusion_inputs
from perception.models.fusion._window_attention import PyramidWindowAttention
from perception.models.fusion.base import FusionModel
from perception.models.fusion.registry import register

__all__ = ["V2XViTFusion", "DelayEncoding"]


class DelayEncoding(nn.Module):
    """x_j + Linear(sinusoid(step_j)): step_j = round(delay_j / delay_step) * ratio, capped at max_len - 1.

    With OpenCOOD's ratio 2 and 100 ms frames the table is indexed in 50 ms steps.
    """

    def __init__(self, dim: int, ratio: int = 2, max_len: int = 100, delay_step: float = 0.1):
        super().__init__()
        if dim % 2:
            raise ValueError(f"the delay encoding needs an even number of channels, got {dim}")
        if delay_step <= 0 or ratio < 1 or max_len < 1:
            raise ValueError(f"need delay_step > 0, ratio >= 1, max_len >= 1; got {delay_step}, {ratio}, {max_len}")
        self.ratio, self.max_len, self.delay_step = ratio, max_len, delay_step
        position = torch.arange(max_len, dtype=torch.float32)[:, None]
        frequency = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
        table = torch.zeros(max_len, dim)
        table[:, 0::2] = torch.sin(position * frequency) / math.sqrt(dim)
        table[:, 1::2] = torch.cos(position * frequency) / math.sqrt(dim)
        self.register_buffer("table", table, persistent=False)
        self.linear = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, delays: torch.Tensor) -> torch.Tensor:
        """x (B, L, H, W, C), delays (B, L) in seconds -> x plus each agent's encoding."""
        steps = (delays / self.delay_step).round().long() * self.ratio
        encoding = self.linear(self.table[steps.clamp(0, self.max_len - 1)].to(x.dtype))
        return x + encoding[:, :, None, None]


class EncoderLayer(nn.Module):
    """x += HMSA(LN(x)); x += MSwin(LN(x)); x += FFN(LN(x)) (OpenCOOD's V2XFusionBlock + PreNorm FFN)."""

    def __init__(self, dim: int, agent_heads: int, agent_dim_head: int, window_heads: tuple[int, ...],
                 window_dim_heads: tuple[int, ...], windows: tuple[int, ...], mlp_dim: int, dropout: float):
        super().__init__()
        self.agent_norm = nn.LayerNorm(dim)
        self.agent_attention = HeterogeneousAgentAttention(dim, agent_heads, agent_dim_head, dropout)
        self.window_norm = nn.LayerNorm(dim)
        self.window_attention = PyramidWindowAttention(dim, window_heads, window_dim_heads, windows, dropout)
        self.feed_forward = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, mlp_dim), nn.GELU(), nn.Dropout(dropout),
                                          nn.Linear(mlp_dim, dim), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor, valid: torch.Tensor, types: torch.Tensor) -> torch.Tensor:
        """x (B, L, H, W, C), valid (B, L, H, W) bool, types (B, L) long -> (B, L, H, W, C)."""
        x = x + self.agent_attention(self.agent_norm(x), valid, types)
        x = x + self.window_attention(self.window_norm(x), valid)
        return x + self.feed_forward(x)


@register("v2xvit")
class V2XViTFusion(FusionModel):
    """V2X-ViT fusion; defaults are OpenCOOD's point_pillar_v2xvit.yaml (at 256 channels: agent attention
    8 heads x 32, windows 4 / 8 / 16 with 16 / 8 / 4 heads of 16 / 32 / 64, FFN 256, dropout 0.3).

    Head widths default to ``channels // heads`` so that a narrower map keeps the same layout.
    """

    # OpenCOOD's shrink header for V2X-ViT: Conv3x3(384 -> 256, stride 2, padding 1) + ReLU + Conv3x3 + ReLU,
    # so the fusion and the heads (Conv1x1 on 256 channels) run at stride 4 of the pillar grid
    uses_shrink_header = True
    shrink_kernel = 3
    shrink_stride = 2

    def __init__(self, channels: int, max_cav: int, depth: int = 3, agent_heads: int = 8,
                 agent_dim_head: int | None = None, window_heads: tuple[int, ...] = (16, 8, 4),
                 window_dim_heads: tuple[int, ...] | None = None, windows: tuple[int, ...] = (4, 8, 16),
                 mlp_dim: int | None = None, dropout: float = 0.3, use_delay_encoding: bool = True,
                 delay_ratio: int = 2, delay_table_size: int = 100, delay_step: float = 0.1):
        super().__init__()
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        window_heads, windows = tuple(window_heads), tuple(windows)
        agent_dim_head = agent_dim_head or _head_width(channels, agent_heads)
        window_dim_heads = tuple(window_dim_heads or (_head_width(channels, m) for m in window_heads))
        self.channels, self.max_cav = channels, max_cav
        self.delay_encoding = DelayEncoding(channels, delay_ratio, delay_table_size, delay_step) \
            if use_delay_encoding else None
        self.layers = nn.ModuleList(
            EncoderLayer(channels, agent_heads, agent_dim_head, window_heads, window_dim_heads, windows,
                         mlp_dim or channels, dropout) for _ in range(depth))

    def forward(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None = None
                ) -> torch.Tensor:
        """(B, n, C, H, W), (B, n, H, W) bool, priors (B, n, 3) (speed, delay s, infrastructure flag) | None
        -> the receiver's fused map (B, C, H, W). Speed is carried but, as in OpenCOOD, unused."""
        priors = check_fusion_inputs(features, mask, priors, self.channels, self.max_cav)
        x = (features * mask[:, :, None].to(features.dtype)).permute(0, 1, 3, 4, 2)  # (B, n, H, W, C)
        types = priors[..., 2].long()
        if self.delay_encoding is not None:
            x = self.delay_encoding(x, priors[..., 1])
        for layer in self.layers:
            x = layer(x, mask, types)
        return x[:, 0].permute(0, 3, 1, 2).contiguous()


def _head_width(channels: int, heads: int) -> int:
    """channels // heads, the default head width; raises unless the channels split evenly."""
    if heads < 1 or channels % heads:
        raise ValueError(f"{channels} channels do not split into {heads} heads; give the head widths")
    return channels // heads
