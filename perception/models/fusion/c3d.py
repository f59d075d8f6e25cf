"""C-3DFusion: the vehicle axis, zero-padded to max_cav, becomes the input channels of a Conv3d over
(C, H, W). Its weights depend on the slot, so the receiver's own map (slot 0) is treated apart."""

from __future__ import annotations

import torch

from perception.models.fusion._conv3d import SingleOutputConv3d
from perception.models.fusion.base import FusionModel
from perception.models.fusion.registry import register

__all__ = ["Channel3DFusion", "pad_slots"]


def pad_slots(features: torch.Tensor, mask: torch.Tensor, max_cav: int) -> torch.Tensor:
    """(B, n, C, H, W) -> (B, max_cav, C, H, W): invalid cells zeroed, missing slots zero (as the paper's
    zero padding of the vehicle axis)."""
    b, n = features.shape[:2]
    if n > max_cav:
        raise ValueError(f"{n} vehicles exceed this model's max_cav of {max_cav}")
    features = features * mask[:, :, None].to(features.dtype)
    if n < max_cav:
        features = torch.cat([features, features.new_zeros(b, max_cav - n, *features.shape[2:])], dim=1)
    return features


@register("c3d")
class Channel3DFusion(FusionModel):
    """Conv3d(max_cav -> 1, kernel k, padding k // 2) + ReLU; ``kernel_size`` 3 (paper) or 1 (ablation).

    It starts as the sum of the slots (each slot's centre tap 1, every other weight and the bias 0): the ego
    alone passes unchanged and a partner's map reaches the head from the first step. From a random start the
    training settled on negative partner weights, which subtract what a partner sees and so erase the objects
    only it sees."""

    def __init__(self, channels: int, max_cav: int, kernel_size: int = 3):
        super().__init__()
        self.max_cav = max_cav
        self.conv = SingleOutputConv3d(max_cav, kernel_size)
        with torch.no_grad():
            self.conv.weight.zero_()
            self.conv.weight[0, :, kernel_size // 2, kernel_size // 2, kernel_size // 2] = 1.0
            self.conv.bias.zero_()

    def forward(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None = None):
        return torch.relu(self.conv(pad_slots(features, mask, self.max_cav)))[:, 0]
