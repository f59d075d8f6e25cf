"""The data a cooperative detector takes and gives between its stages: a receiver's request, a training
sample, and one frame's per-vehicle encoding (shared by every receiver of the frame)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from perception.head import Detections

__all__ = ["Encoding", "Request", "Sample", "REQUEST_KINDS", "SINGLE_VEHICLE_MODES"]

SINGLE_VEHICLE_MODES = ("none", "late", "early")
REQUEST_KINDS = ("boxes", "sparse", "full", "points")


@dataclass
class Request:
    """One receiver's detection job: its index in the frame and, per partner index, what it asks for."""

    receiver: int
    partners: Mapping[int, str] = field(default_factory=dict)
    sparse_fraction: float = 0.1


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
    best anchor score per cell of the vehicle's own head; ``solo``: its own detections, in its frame.
    """

    clouds: list[torch.Tensor]
    poses: np.ndarray
    local: torch.Tensor | None = None
    sent: torch.Tensor | None = None
    received: torch.Tensor | None = None
    stages: list[torch.Tensor] | None = None
    confidence: torch.Tensor | None = None
    solo: list[Detections] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.poses)
