"""S-AdaFusion, the AdaFusion paper's best model: the max and the mean over vehicles, stacked as two input
channels of a Conv3d that learns, per cell and feature, how to combine them (55 weights at kernel 3)."""

from __future__ import annotations

import torch

from perception.fusion._conv3d import SingleOutputConv3d
from perception.fusion.base import FusionModel
from perception.fusion.pooling import masked_max, masked_mean
from perception.fusion.registry import register

__all__ = ["SpatialAdaFusion"]


@register("sada")
class SpatialAdaFusion(FusionModel):
    """Conv3d(2 -> 1, kernel k over C, H, W) + ReLU on [max, mean]; ``kernel_size`` 3 (paper) or 1 (ablation)."""

    def __init__(self, channels: int, max_cav: int, kernel_size: int = 3):
        super().__init__()
        self.conv = SingleOutputConv3d(2, kernel_size)

    def forward(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None = None):
        pooled = torch.stack([masked_max(features, mask), masked_mean(features, mask)], dim=1)
        return torch.relu(self.conv(pooled))[:, 0]
