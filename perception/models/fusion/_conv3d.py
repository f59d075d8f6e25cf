"""A Conv3d with one output channel, computed as one 2D convolution per depth tap.

S-AdaFusion and C-3DFusion convolve (C, H, W) volumes with a handful of input channels into one. Torch's
CPU Conv3d falls back to a slow kernel for so few channels (tens of ms at the lite size); the same sum as
``conv2d`` over every depth slice, with the k depth taps as k output channels, then shifted and added, is
several times faster and identical. The parameters stay those of an ``nn.Conv3d``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["SingleOutputConv3d"]


class SingleOutputConv3d(nn.Conv3d):
    """``nn.Conv3d(in_channels, 1, kernel_size, padding=kernel_size // 2)`` (odd cubic kernels), same weights
    and results, evaluated by depth taps."""

    def __init__(self, in_channels: int, kernel_size: int):
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}")
        super().__init__(in_channels, 1, kernel_size, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, I, D, H, W) -> (B, 1, D, H, W)."""
        b, i, d, h, w = x.shape
        k, p = self.kernel_size[0], self.padding[0]
        # (B D, I, H, W) in channels-last memory, in one copy: (B, D, H, W, I) contiguous is that layout.
        slices = x.permute(0, 2, 3, 4, 1).contiguous().view(b * d, h, w, i).permute(0, 3, 1, 2)
        taps = F.conv2d(slices, self.weight[0].transpose(0, 1), padding=p)  # (B D, k, H, W): tap t of slice d
        taps = taps.view(b, d, k, h, w)
        out = taps[:, :, p].clone()
        for t in range(k):
            shift = t - p  # output depth z reads input depth z + shift
            if shift > 0:
                out[:, :-shift] += taps[:, shift:, t]
            elif shift < 0:
                out[:, -shift:] += taps[:, :shift, t]
        return (out + self.bias.view(1, 1, 1, 1))[:, None]
