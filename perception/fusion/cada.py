"""C-AdaFusion: squeeze-and-excitation over the vehicle axis. Global average and max of each vehicle's map
give a weight per vehicle, which scales its map before a 1x1x1 Conv3d merges the vehicles."""

from __future__ import annotations

import torch
from torch import nn

from perception.fusion._conv3d import SingleOutputConv3d
from perception.fusion.base import FusionModel
from perception.fusion.c3d import pad_slots
from perception.fusion.registry import register

__all__ = ["ChannelAdaFusion"]


@register("cada")
class ChannelAdaFusion(FusionModel):
    """Linear(2M -> M) -> Sigmoid -> Linear(M -> M) -> ReLU on [avg, max] (the order of the public code; the
    paper's text has ReLU before Sigmoid), then Conv3d(M -> 1, kernel 1) + ReLU; M = max_cav."""

    def __init__(self, channels: int, max_cav: int):
        super().__init__()
        self.max_cav = max_cav
        self.excite = nn.Sequential(nn.Linear(2 * max_cav, max_cav, bias=False), nn.Sigmoid(),
                                    nn.Linear(max_cav, max_cav, bias=False), nn.ReLU())
        self.conv = SingleOutputConv3d(max_cav, 1)

    def forward(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None = None):
        x = pad_slots(features, mask, self.max_cav)  # (B, M, C, H, W)
        squeezed = torch.cat([x.mean(dim=(2, 3, 4)), x.amax(dim=(2, 3, 4))], dim=1)
        weights = self.excite(squeezed)[:, :, None, None, None]
        return torch.relu(self.conv(x * weights))[:, 0]
