"""The ego gate: a fusion option (``ego_gate=True``) that lets the receiver keep its own map where the fused map
disagrees with it.

A partner's map arrives late (the environment's latency: a frame or two) and misplaced (localisation error),
so a moving object shows up where it was, next to where the receiver sees it now. A model that pools over
vehicles (F-Cooper's max, S-AdaFusion's max and mean) cannot tell the receiver's current map from the others
and keeps both. The gate, ``out = ego + g * (fused - ego)`` with ``g = sigmoid(conv3x3([ego, fused]))`` per
cell, can: it learns to close where the receiver's own map has evidence against what the others add, and to
stay open where the receiver sees nothing (what only partners see). It starts open (``g = sigmoid(4) = 0.98``,
zero weights): at initialisation it is the plain model, so a trained model's weights load unchanged.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["EgoGate", "conv3x3_to_one"]

OPEN_BIAS = 4.0


class EgoGate(nn.Module):
    """(ego (B, C, H, W), fused (B, C, H, W)) -> (B, C, H, W): ``ego + g (fused - ego)``, one gate per cell."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(2 * channels, 1, kernel_size=3, padding=1)
        nn.init.zeros_(self.conv.weight)
        nn.init.constant_(self.conv.bias, OPEN_BIAS)

    def forward(self, ego: torch.Tensor, fused: torch.Tensor) -> torch.Tensor:
        c = ego.shape[1]
        weight, bias = self.conv.weight, self.conv.bias
        gate = torch.sigmoid(conv3x3_to_one(ego, weight[:, :c]) + conv3x3_to_one(fused, weight[:, c:]) + bias)
        return ego + gate[:, None] * (fused - ego)


def conv3x3_to_one(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``conv2d(x, weight, padding=1)[:, 0]`` for one output channel, (B, C, H, W) -> (B, H, W), as one matrix
    product of the nine taps' weights with every cell's features and a shifted sum of the nine planes: the
    same sum as the convolution (up to rounding), which oneDNN computes several times slower for one output
    channel. Reads channels-last memory as it lies."""
    b, c, h, w = x.shape
    if weight.shape != (1, c, 3, 3):
        raise ValueError(f"weight must have shape (1, {c}, 3, 3), got {tuple(weight.shape)}")
    taps = torch.matmul(x.permute(0, 2, 3, 1), weight[0].reshape(c, 9))  # (B, H, W, 9): tap dy dx
    padded = x.new_zeros(b, h + 2, w + 2)
    for dy in range(3):
        for dx in range(3):
            padded[:, 2 - dy:h + 2 - dy, 2 - dx:w + 2 - dx] += taps[..., 3 * dy + dx]
    return padded[:, 1:h + 1, 1:w + 1]
