"""S-AdaFusion, the AdaFusion paper's best model: the max and the mean over vehicles, stacked as two input
channels of a Conv3d that learns, per cell and feature, how to combine them (55 weights at kernel 3)."""

from __future__ import annotations

import torch

from perception.models.fusion._conv3d import SingleOutputConv3d
from perception.models.fusion.pooling import PoolingFusion
from perception.models.fusion.registry import register

__all__ = ["SpatialAdaFusion"]


@register("sada")
class SpatialAdaFusion(PoolingFusion):
    """Conv3d(2 -> 1, kernel k over C, H, W) + ReLU on [max, mean]; ``kernel_size`` 3 (paper) or 1 (ablation)."""

    def __init__(self, channels: int, max_cav: int, kernel_size: int = 3):
        super().__init__()
        self.conv = SingleOutputConv3d(2, kernel_size)

    def from_pooled(self, pooled: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.conv(pooled))[:, 0]
