"""The detectors the environment runs, behind one small interface.

``prepare(frame, key)`` does the once-per-frame work -- every vehicle encoded in its own frame and its own
detections decoded -- and ``detect(state, requests)`` fuses for a batch of receivers. ``payload`` sizes the
messages. :class:`LearnedBackend` wraps a :class:`~perception.detector.CooperativeDetector` (a shipped name,
a checkpoint path or an instance); :class:`OracleBackend` is the visibility detector of :mod:`coopenv.oracle`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from coopenv.comm import PayloadSizes
from coopenv.oracle import OracleDetector
from perception.config import DetectorConfig, load_preset
from perception.detector import CooperativeDetector
from perception.head import Detections
from perception.resolve import resolve_detector
from perception.scene import Frame
from perception.structures import Encoding, Request

__all__ = ["Backend", "OracleBackend", "LearnedBackend", "make_backend", "DEFAULT_DETECTOR"]

# The environment's default detector: the shipped lite S-AdaFusion (perception/weights/).
DEFAULT_DETECTOR = "lite-sada"


class Backend:
    """What the environment needs of a detector."""

    name: str
    payload: PayloadSizes
    extent: tuple[float, float, float, float]  # x_min, y_min, x_max, y_max of a vehicle's detection range

    def prepare(self, frame: Frame, key: int) -> tuple[object, list[Detections]]:
        """Per-frame state and every vehicle's own detections (in its own frame)."""
        raise NotImplementedError

    def detect(self, state: object, requests: Sequence[Request]) -> list[Detections]:
        """Detections of each request, in its receiver's frame."""
        raise NotImplementedError


def _extent(config: DetectorConfig) -> tuple[float, float, float, float]:
    x0, y0, _, x1, y1, _ = config.point_range
    return x0, y0, x1, y1


class OracleBackend(Backend):
    """The visibility detector, with messages sized as ``preset``'s learned detector would send them."""

    name = "oracle"

    def __init__(self, preset: str = "lite", bytes_per_value: int = 2, sparse_fraction: float = 0.1, seed: int = 0,
                 **oracle_options):
        config = load_preset(preset)
        rows, cols = config.feature_size
        channels = config.shrink_channels // max(config.compression_ratio, 1)
        self.payload = PayloadSizes(rows * cols, channels, bytes_per_value, sparse_fraction)
        self.extent = _extent(config)
        x0, y0, x1, y1 = self.extent
        self.oracle = OracleDetector(self.extent, (x1 - x0) * (y1 - y0) / (rows * cols), self.payload.sparse_cells,
                                     seed=seed, **oracle_options)

    def prepare(self, frame: Frame, key: int):
        state = self.oracle.prepare(frame, key)
        return state, self.oracle.solo(state)

    def detect(self, state, requests: Sequence[Request]) -> list[Detections]:
        return self.oracle.detect(state, requests)


class LearnedBackend(Backend):
    """A learned cooperative detector; messages are its transmitted maps (after the channel compressor)."""

    def __init__(self, detector: CooperativeDetector, bytes_per_value: int = 2, sparse_fraction: float = 0.1):
        self.detector = detector.eval()
        self.name = f"{detector.config.name}-{detector.fusion_name}"
        rows, cols = detector.feature_size
        self.payload = PayloadSizes(rows * cols, _values_per_cell(detector), bytes_per_value, sparse_fraction)
        self.extent = _extent(detector.config)
        self.sparse_fraction = sparse_fraction

    @torch.no_grad()
    def prepare(self, frame: Frame, key: int):
        """Encode every vehicle once; keep its map in float16 (a frame's state may be cached for a whole
        episode) and what it detects alone."""
        cavs = list(frame.cavs.values())
        encoding = self.detector.encode([c.points for c in cavs], np.stack([c.pose for c in cavs]).reshape(-1, 4, 4))
        state = _Stored(
            clouds=encoding.clouds if self.detector.fusion_name == "early" else [],
            poses=encoding.poses, local=None if encoding.local is None else encoding.local.half(),
            stages=None if encoding.stages is None else [s.half() for s in encoding.stages],
            confidence=encoding.confidence.half(), speeds=np.array([c.speed for c in cavs]))
        state.solo = list(encoding.solo)
        return state, state.solo

    @torch.no_grad()
    def detect(self, state, requests: Sequence[Request]) -> list[Detections]:
        return self.detector.detect_batch(self._encoding(state, requests), requests,
                                          speeds=state.speeds if self.detector.intermediate else None)

    def _encoding(self, state: _Stored, requests: Sequence[Request]) -> Encoding:
        """The detector's encoding back from the stored state; the transmitted and received maps (the channel
        compressor's output, decoded) are recomputed only when a request needs a map."""
        encoding = Encoding(state.clouds, state.poses, solo=state.solo)
        encoding.confidence = state.confidence.float()
        if any(kind in ("full", "sparse") for r in requests for kind in r.partners.values()):
            encoding.local = state.local.float()
            encoding.stages = None if state.stages is None else [s.float() for s in state.stages]
            encoding.sent, encoding.received = self.detector.transmit(encoding.local)
        return encoding


@dataclass
class _Stored:
    """A frame's encoding as the learned backend keeps it: maps in float16, clouds only for early fusion."""

    clouds: list
    poses: np.ndarray
    local: torch.Tensor | None
    stages: list[torch.Tensor] | None
    confidence: torch.Tensor
    speeds: np.ndarray
    solo: list[Detections] = field(default_factory=list)


def _values_per_cell(detector: CooperativeDetector) -> float:
    """Values a full message carries per cell of the output map (all stage maps, for stage-fusing models)."""
    c = detector.config
    if detector.fuses_stages:
        rows, cols = detector.feature_size
        h, w = c.grid_size
        values, stride = 0, 1
        for s, channels in zip(c.backbone.layer_strides, c.backbone.num_filters, strict=True):
            stride *= s
            values += channels * (h // stride) * (w // stride)
        return values / (rows * cols)
    if detector.compressor is not None:
        return detector.compressor.sent_channels
    return detector.head.cls.in_channels if detector.intermediate else 1


def make_backend(detector: str | CooperativeDetector | Backend, device: str | None = None, bytes_per_value: int = 2,
                 sparse_fraction: float = 0.1, seed: int = 0) -> Backend:
    """``"oracle"``, a shipped detector name (``perception.pretrained_names()``), a checkpoint path, a
    :class:`CooperativeDetector` or a ready :class:`Backend`."""
    if isinstance(detector, Backend):
        return detector
    if isinstance(detector, CooperativeDetector):
        return LearnedBackend(detector.to(device) if device else detector, bytes_per_value, sparse_fraction)
    if detector == "oracle":
        return OracleBackend(bytes_per_value=bytes_per_value, sparse_fraction=sparse_fraction, seed=seed)
    if not isinstance(detector, str):
        raise ValueError(f"detector must be 'oracle', a shipped name, a checkpoint path or a CooperativeDetector, "
                         f"got {type(detector).__name__}")
    return LearnedBackend(resolve_detector(detector, device=device), bytes_per_value, sparse_fraction)
