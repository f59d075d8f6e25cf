"""C-AdaFusion: squeeze-and-excitation over the vehicle axis. Global average and max of each vehicle's map
give a weight per vehicle, which scales its map before a 1x1x1 Conv3d merges the vehicles."""

from __future__ import annotations

import torch
from torch import nn

from perception.models.fusion._conv3d import SingleOutputConv3d
from perception.models.fusion.base import FusionModel
from perception.models.fusion.c3d import pad_slots
from perception.models.fusion.registry import register

__all__ = ["ChannelAdaFusion"]


@register("cada")
class ChannelAdaFusion(FusionModel):
    """Linear(2M -> M) -> Sigmoid -> Linear(M -> M) -> ReLU on [avg, max] (the order of the public code; the
    paper's text has ReLU before Sigmoid), then Conv3d(M -> 1, kernel 1) + ReLU; M = max_cav.

    Initialised at the identity for the receiver: the first linear layer 0 (the sigmoid gives 0.5),
    the second 2 I, so every slot's excitation weight starts at 1, and the Conv3d weight 1 on slot 0, 0 on the
    others, bias 0. A fresh model returns the receiver's map (ReLU'd: the maps it fuses are non-negative)
    instead of PyTorch's random init, whose ReLU'd excitation zeroed it; the partners' weights grow from 0.
    The random init is still drawn first, so the torch RNG stream (and every layer built after this one) is
    unchanged; loaded weights replace all of it."""

    def __init__(self, channels: int, max_cav: int):
        super().__init__()
        self.max_cav = max_cav
        self.excite = nn.Sequential(nn.Linear(2 * max_cav, max_cav, bias=False), nn.Sigmoid(),
                                    nn.Linear(max_cav, max_cav, bias=False), nn.ReLU())
        self.conv = SingleOutputConv3d(max_cav, 1)
        self.reset_to_identity()

    @torch.no_grad()
    def reset_to_identity(self) -> None:
        """The identity initialisation described in the class docstring."""
        self.excite[0].weight.zero_()
        self.excite[2].weight.copy_(2.0 * torch.eye(self.max_cav))
        self.conv.weight.zero_()
        self.conv.weight[0, 0] = 1.0
        self.conv.bias.zero_()

    def forward(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None = None):
        x = pad_slots(features, mask, self.max_cav)  # (B, M, C, H, W)
        squeezed = torch.cat([x.mean(dim=(2, 3, 4)), x.amax(dim=(2, 3, 4))], dim=1)
        weights = self.excite(squeezed)[:, :, None, None, None]
        return torch.relu(self.conv(x * weights))[:, 0]
