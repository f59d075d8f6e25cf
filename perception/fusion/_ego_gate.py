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

__all__ = ["EgoGate"]

OPEN_BIAS = 4.0


class EgoGate(nn.Module):
    """(ego (B, C, H, W), fused (B, C, H, W)) -> (B, C, H, W): ``ego + g (fused - ego)``, one gate per cell."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(2 * channels, 1, kernel_size=3, padding=1)
        nn.init.zeros_(self.conv.weight)
        nn.init.constant_(self.conv.bias, OPEN_BIAS)

    def forward(self, ego: torch.Tensor, fused: torch.Tensor) -> torch.Tensor:
        gate = torch.sigmoid(self.conv(torch.cat([ego, fused], dim=1)))
        return ego + gate * (fused - ego)
