"""The interface of a fusion model: :class:`FusionModel`, which every registered model subclasses.

A model maps the receiver-aligned feature maps of up to ``max_cav`` vehicles to one map:

    forward(features (B, n, C, H, W), mask (B, n, H, W) bool, priors (B, n, 3) | None) -> (B, C, H, W)

Slot 0 is the receiver (ego). ``mask`` marks the cells a vehicle actually sent and that landed inside the
receiver's grid; padded slots are all False with zero features, and must never change the output (nor must
the features of masked cells). ``priors`` carries per vehicle (speed m/s, time delay s, infrastructure flag),
which V2X-ViT encodes; ``None`` means speed 0, no delay, a vehicle.

The class attributes below tell :class:`perception.models.detector.CooperativeDetector` where the model sits in the
network; a model overrides those that differ from the defaults.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import nn

__all__ = ["FusionModel"]


class FusionModel(nn.Module):
    """Base class of the fusion models; built as ``cls(channels=C, max_cav=M, **options)``.

    Attributes the detector reads (class-level, with these defaults):

    - ``fuses_stages``: False: one model fuses the backbone's output map (after the shrink header, if any)
      and the channel compressor applies; True: the detector builds one model per backbone stage (``channels``
      is then that stage's width), fuses every stage before the upsampling, and uses neither the shrink header
      nor the compressor (AttFuse).
    - ``uses_shrink_header``: True: the backbone's output goes through the preset's shrink header (to
      ``shrink_channels``, when the preset has one) before the model and the head. Ignored when
      ``fuses_stages``.
    - ``shrink_kernel``, ``shrink_stride``: the shrink header's convolution kernel and stride (1 and 1: a 1x1
      projection at the backbone's resolution; V2VNet and V2X-ViT use OpenCOOD's 3x3 with stride 2). The
      preset's pillar grid must be divisible by the resulting output stride.
    - ``pooled_inputs``: False: the model takes the fusion stack (``forward``). True: it reads nothing but the
      masked max and mean over the vehicles, so at inference the detector computes those two straight from the
      cells the partners sent (:func:`perception.models.stacking.pooled_maps`, the same numbers, no stack to
      build) and passes them, (B, 2, C, H, W), to the model's ``from_pooled`` -> (B, C, H, W), which it must
      then have (:class:`~perception.models.fusion.pooling.PoolingFusion`).
    """

    fuses_stages: ClassVar[bool] = False
    uses_shrink_header: ClassVar[bool] = True
    shrink_kernel: ClassVar[int] = 1
    shrink_stride: ClassVar[int] = 1
    pooled_inputs: ClassVar[bool] = False

    def __init__(self):
        super().__init__()
        self.ego_gate: nn.Module | None = None  # build_fusion(..., ego_gate=True) sets one; the detector applies it

    def forward(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None = None
                ) -> torch.Tensor:
        """(B, n, C, H, W) features, (B, n, H, W) bool mask, (B, n, 3) priors or None -> (B, C, H, W)."""
        raise NotImplementedError
