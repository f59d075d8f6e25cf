"""The data a cooperative detector takes and gives between its stages: a receiver's request, a training
sample, and one frame's per-vehicle encoding (shared by every receiver of the frame)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from perception.models.head import Detections
from perception.models.modes import is_intermediate

__all__ = ["Encoding", "Request", "Sample", "REQUEST_KINDS", "check_request"]

REQUEST_KINDS = ("boxes", "sparse", "full", "points")


@dataclass
class Request:
    """One receiver's detection job: its index in the frame and, per partner index, what it asks for. A
    ``"sparse"`` partner sends the ``sparse_fraction`` of its cells (or its own entry of ``fractions``) that
    score best on its confidence times the receiver's request map (Where2comm: 1 - the receiver's own
    confidence, moved into the sender's grid)."""

    receiver: int
    partners: Mapping[int, str] = field(default_factory=dict)
    sparse_fraction: float = 0.1
    fractions: Mapping[int, float] = field(default_factory=dict)

    def fraction(self, partner: int) -> float:
        """The cell fraction ``partner``'s sparse message carries."""
        return self.fractions.get(partner, self.sparse_fraction)


def check_request(request: Request, n: int, fusion: str, max_cav: int) -> None:
    """``ValueError`` unless ``request`` is one a ``fusion`` detector can serve in a frame of ``n`` vehicles:
    a receiver and distinct partners among them, kinds that the fusion mode takes, a sparse fraction in
    (0, 1], and at most ``max_cav`` vehicles whose maps are fused."""
    intermediate = is_intermediate(fusion)
    if not 0 <= request.receiver < n:
        raise ValueError(f"receiver {request.receiver} is not one of the frame's {n} vehicles")
    for partner, kind in request.partners.items():
        if kind not in REQUEST_KINDS:
            raise ValueError(f"request kind {kind!r} for partner {partner}; choose from {REQUEST_KINDS}")
        if not 0 <= partner < n or partner == request.receiver:
            raise ValueError(f"partner {partner} is not another of the frame's {n} vehicles")
        if kind in ("full", "sparse") and not intermediate:
            raise ValueError(f"a {fusion!r} detector cannot fuse {kind!r} feature maps; it takes "
                             f"'boxes'{' or points' if fusion == 'early' else ''}")
        if kind == "points" and fusion != "early":
            raise ValueError(f"only an 'early' detector takes 'points', this one is {fusion!r}")
    for fraction in (request.sparse_fraction, *request.fractions.values()):
        if not 0 < fraction <= 1:
            raise ValueError(f"sparse fractions must be in (0, 1], got {fraction}")
    slots = 1 + sum(kind in ("full", "sparse") for kind in request.partners.values())
    if slots > max_cav:
        raise ValueError(f"{slots} vehicles exceed max_cav = {max_cav}")


@dataclass
class Sample:
    """A training sample: clouds (ego first) in each vehicle's frame, their poses, and ground truth in the
    ego's frame."""

    clouds: Sequence[np.ndarray | torch.Tensor]
    poses: np.ndarray
    gt_boxes: np.ndarray
    gt_labels: np.ndarray


@dataclass
class Encoding:
    """One frame's per-vehicle products, computed once and shared by every receiver.

    ``local``: each vehicle's map as it uses it itself; ``sent``: the map it transmits (after the channel
    compressor's encoder; the same as ``local`` without one); ``received``: ``sent`` decoded as a receiver
    sees it; ``stages``: per backbone stage (models that fuse every stage); ``confidence`` (n, H, W): the
    best anchor score per cell of the vehicle's own head; ``ego_detections``: its own detections, in its frame;
    ``map_frames`` (n, 4, 4): each vehicle's ``map_from_sensor``, how its maps were turned into world axes and
    moved onto the lattice (:mod:`perception.models.orientation`), None when they are in the sensor frames.
    """

    clouds: list[torch.Tensor]
    poses: np.ndarray
    local: torch.Tensor | None = None
    sent: torch.Tensor | None = None
    received: torch.Tensor | None = None
    stages: list[torch.Tensor] | None = None
    confidence: torch.Tensor | None = None
    ego_detections: list[Detections] = field(default_factory=list)
    map_frames: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.poses)
