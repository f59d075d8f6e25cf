"""AttFuse (OPV2V): per BEV cell, scaled dot-product attention of the receiver's feature over the vehicles
covering the cell, with queries, keys and values all equal to the features (no weights). Applied after
each of the backbone's stages (the detector fuses every stage before upsampling)."""

from __future__ import annotations

import math

import torch

from perception.models.fusion.base import FusionModel
from perception.models.fusion.registry import register

__all__ = ["AttentionFusion"]


@register("att")
class AttentionFusion(FusionModel):
    """softmax over valid vehicles j of <x_ego, x_j> / sqrt(C), times x_j; cells no vehicle covers are 0."""

    uses_shrink_header = False
    fuses_stages = True

    def __init__(self, channels: int, max_cav: int):
        super().__init__()

    def forward(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None = None):
        ego = features[:, :1]
        scores = (features * ego).sum(dim=2) / math.sqrt(features.shape[2])  # (B, n, H, W)
        scores = scores.masked_fill(~mask, float("-inf"))
        weights = torch.softmax(scores, dim=1).nan_to_num(0.0)  # all-masked cells give NaN -> 0
        return (weights[:, :, None] * features).sum(dim=1)
