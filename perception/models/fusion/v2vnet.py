"""V2VNet (Wang et al., ECCV 2020) as OpenCOOD builds it: a graph whose nodes are the vehicles' maps, with
``num_iterations`` rounds of message passing and a ConvGRU node update; the receiver's final state goes
through a per-cell Linear(C, C).

One round, for every node i: the message from node j is ``Conv3x3([h_j, h_i]) * mask_j``; the messages are
averaged (or max-pooled) over the vehicles covering the cell, and ``h_i <- ConvGRU(input=[h_i, message],
hidden=h_i)``. Since the message conv is linear in ``[h_j, h_i]`` it splits into a sender and a receiver part,
so a round costs n convolutions instead of OpenCOOD's n^2, with the same result.

Differences from OpenCOOD (same layers and parameter count):
- OpenCOOD's GRU starts every step from a zero hidden state, so its reset gate and the hidden-state half of
  both GRU convolutions never act (about 2.9 M of the 6.55 M parameters get no gradient). Here the hidden
  state is the node's current state, as in the V2VNet paper; ``gru_hidden="zeros"`` restores OpenCOOD.
- Cells a sender does not cover are zeroed before they enter any convolution and the mean runs over the
  vehicles covering each cell; with full masks this equals OpenCOOD's mean over the vehicles.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from perception.models.fusion._convgru import ConvGRUCell
from perception.models.fusion._inputs import check_fusion_inputs
from perception.models.fusion.base import FusionModel
from perception.models.fusion.registry import register

__all__ = ["V2VNetFusion"]


@register("v2vnet")
class V2VNetFusion(FusionModel):
    """V2VNet fusion; defaults are OpenCOOD's point_pillar_v2vnet.yaml (2 rounds, 3x3 kernels, mean)."""

    # OpenCOOD's shrink header for V2VNet: Conv3x3(384 -> 256, stride 2, padding 1) + ReLU + Conv3x3 + ReLU,
    # so the fusion and the heads (Conv1x1 on 256 channels) run at stride 4 of the pillar grid
    uses_shrink_header = True
    shrink_kernel = 3
    shrink_stride = 2

    def __init__(self, channels: int, max_cav: int, num_iterations: int = 2, kernel_size: int = 3,
                 aggregation: str = "avg", gru_hidden: str = "state"):
        super().__init__()
        if num_iterations < 1:
            raise ValueError(f"num_iterations must be >= 1, got {num_iterations}")
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}")
        if aggregation not in ("avg", "max"):
            raise ValueError(f"aggregation must be 'avg' or 'max', got {aggregation!r}")
        if gru_hidden not in ("state", "zeros"):
            raise ValueError(f"gru_hidden must be 'state' or 'zeros', got {gru_hidden!r}")
        self.channels, self.max_cav = channels, max_cav
        self.num_iterations, self.aggregation, self.gru_hidden = num_iterations, aggregation, gru_hidden
        self.message = nn.Conv2d(2 * channels, channels, kernel_size, padding=kernel_size // 2)
        self.gru = ConvGRUCell(2 * channels, channels, kernel_size)
        self.output = nn.Linear(channels, channels)

    def forward(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None = None
                ) -> torch.Tensor:
        """(B, n, C, H, W), (B, n, H, W) bool, priors (unused) -> the receiver's fused map (B, C, H, W)."""
        check_fusion_inputs(features, mask, priors, self.channels, self.max_cav)
        b, n, c, h, w = features.shape
        cover = mask[:, :, None].to(features.dtype)  # (B, n, 1, H, W)
        count = cover.sum(dim=1)  # (B, 1, H, W): vehicles covering each cell
        states = features * cover
        for step in range(self.num_iterations):
            # only the receiver's state is read after the last round, so only it is updated there
            receivers = states[:, :1] if step == self.num_iterations - 1 else states
            message = self._aggregate(states, receivers, cover, count)
            hidden = receivers if self.gru_hidden == "state" else torch.zeros_like(receivers)
            updated = self.gru(torch.cat([receivers, message], dim=2).flatten(0, 1), hidden.flatten(0, 1))
            states = updated.view(receivers.shape)
        return self.output(states[:, 0].permute(0, 2, 3, 1)).permute(0, 3, 1, 2)

    def _aggregate(self, senders: torch.Tensor, receivers: torch.Tensor, cover: torch.Tensor, count: torch.Tensor
                   ) -> torch.Tensor:
        """Mean (or max) over the covering senders j of Conv([h_j, h_i]) * mask_j, for each receiver i."""
        b, n, c, h, w = senders.shape
        weight, pad = self.message.weight, self.message.padding
        sent = F.conv2d((senders * cover).flatten(0, 1), weight[:, :c], None, padding=pad).view(b, n, c, h, w)
        own = F.conv2d(receivers.flatten(0, 1), weight[:, c:], self.message.bias, padding=pad)
        own = own.view(receivers.shape)
        covered = count[:, None] > 0  # (B, 1, 1, H, W)
        if self.aggregation == "avg":
            pooled = (sent * cover).sum(dim=1, keepdim=True) / count[:, None].clamp_min(1.0)
        else:
            pooled = sent.masked_fill(cover == 0, float("-inf")).amax(dim=1, keepdim=True)
            pooled = torch.where(covered, pooled, torch.zeros_like(pooled))
        return torch.where(covered, pooled + own, torch.zeros_like(own))
