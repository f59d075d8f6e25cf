"""MaxFusion (F-Cooper) and AvgFusion: the element-wise max or the mean over the vehicles that cover a cell; and
:class:`PoolingFusion`, the base of the models that read nothing but those two (S-AdaFusion too), which the
detector can then feed without building the fusion stack."""

from __future__ import annotations

import torch

from perception.models.fusion.base import FusionModel
from perception.models.fusion.registry import register

__all__ = ["PoolingFusion", "MaxFusion", "AvgFusion", "masked_max", "masked_mean"]


def masked_max(features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, n, C, H, W) -> (B, C, H, W): max over valid slots; 0 where no slot is valid."""
    valid = mask[:, :, None]
    fused = features.masked_fill(~valid, float("-inf")).amax(dim=1)
    return torch.where(valid.any(dim=1), fused, torch.zeros_like(fused))


def masked_mean(features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, n, C, H, W) -> (B, C, H, W): mean over valid slots (the overlap); 0 where no slot is valid."""
    valid = mask[:, :, None].to(features.dtype)
    return (features * valid).sum(dim=1) / valid.sum(dim=1).clamp_min(1.0)


class PoolingFusion(FusionModel):
    """A fusion model of the masked max and mean over vehicles alone: ``forward(features, mask)`` is
    ``from_pooled(stack([masked_max(features, mask), masked_mean(features, mask)], dim=1))``. At inference the
    detector (``pooled_inputs``) computes the two straight from the cells the partners sent
    (:func:`perception.models.stacking.pooled_maps`, the same numbers) instead of a (B, n, C, H, W) stack, which
    costs more than the model itself."""

    pooled_inputs = True

    def forward(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None = None):
        return self.from_pooled(torch.stack([masked_max(features, mask), masked_mean(features, mask)], dim=1))

    def from_pooled(self, pooled: torch.Tensor) -> torch.Tensor:
        """(B, 2, C, H, W): the max and the mean over the valid slots -> (B, C, H, W) fused map."""
        raise NotImplementedError


@register("max")
class MaxFusion(PoolingFusion):
    """F-Cooper: the element-wise maximum over vehicles."""

    def __init__(self, channels: int, max_cav: int):
        super().__init__()

    def forward(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None = None):
        return masked_max(features, mask)

    def from_pooled(self, pooled: torch.Tensor) -> torch.Tensor:
        return pooled[:, 0]


@register("avg")
class AvgFusion(PoolingFusion):
    """AvgFusion: the mean at the overlaps (where summation would weight overlaps more)."""

    def __init__(self, channels: int, max_cav: int):
        super().__init__()

    def forward(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None = None):
        return masked_mean(features, mask)

    def from_pooled(self, pooled: torch.Tensor) -> torch.Tensor:
        return pooled[:, 1]
