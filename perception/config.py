"""Detector configuration: a frozen dataclass per part, loaded from the YAML presets in ``configs/``.

A preset fixes the sensor range, the pillar grid, the backbone, the anchors and post-processing; the fusion
model is chosen separately by name. ``paper-opv2v`` reproduces the AdaFusion paper's models (parameter
counts of its Table 1), ``paper-codd`` the same on CODD's height range, ``lite`` is sized for CPUs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

__all__ = ["AnchorClass", "BackboneConfig", "DetectorConfig", "load_preset", "preset_names"]


@dataclass(frozen=True)
class AnchorClass:
    """Anchors of one class: size (l, w, h), centre height in the sensor frame, the yaws placed at every
    cell, and the IoU thresholds of target assignment (positive above ``positive``, negative below
    ``negative``, ignored in between)."""

    name: str
    label: int
    size: tuple[float, float, float]
    z: float
    yaws: tuple[float, ...] = (0.0, 1.5707963267948966)
    positive: float = 0.6
    negative: float = 0.45

    def __post_init__(self):
        if len(self.size) != 3 or min(self.size) <= 0:
            raise ValueError(f"anchor class {self.name!r}: size must be three positive numbers, got {self.size}")
        if not 0 <= self.negative <= self.positive <= 1:
            raise ValueError(f"anchor class {self.name!r}: need 0 <= negative <= positive <= 1, "
                             f"got {self.negative} and {self.positive}")
        if not self.yaws:
            raise ValueError(f"anchor class {self.name!r}: yaws must not be empty")


@dataclass(frozen=True)
class BackboneConfig:
    """The PointPillars / OpenCOOD BEV pyramid: per block, the number of extra 3x3 convs, the stride and
    the filters; per block an upsampling deconvolution to a common resolution."""

    layer_nums: tuple[int, ...] = (3, 5, 8)
    layer_strides: tuple[int, ...] = (2, 2, 2)
    num_filters: tuple[int, ...] = (64, 128, 256)
    upsample_strides: tuple[int, ...] = (1, 2, 4)
    num_upsample_filters: tuple[int, ...] = (128, 128, 128)

    def __post_init__(self):
        lengths = {len(v) for v in dataclasses.astuple(self)}
        if len(lengths) != 1:
            raise ValueError(f"backbone lists must have equal lengths, got {dataclasses.asdict(self)}")

    @property
    def out_channels(self) -> int:
        return sum(self.num_upsample_filters)

    @property
    def out_stride(self) -> int:
        """Stride of the output map relative to the pillar grid."""
        return self.layer_strides[0] // self.upsample_strides[0]


@dataclass(frozen=True)
class DetectorConfig:
    """Everything but the fusion model. Ranges in metres in the sensor frame."""

    name: str
    point_range: tuple[float, float, float, float, float, float]  # x_min, y_min, z_min, x_max, y_max, z_max
    pillar_size: tuple[float, float]
    anchors: tuple[AnchorClass, ...]
    max_points_per_pillar: int = 32
    max_pillars_train: int = 32000
    max_pillars_test: int = 70000
    # The sensor vehicle's own footprint (x_min, y_min, x_max, y_max), whose points are dropped; None keeps all.
    own_vehicle: tuple[float, float, float, float] | None = (-1.95, -1.1, 2.95, 1.1)
    pfn_channels: int = 64
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    shrink_channels: int = 256
    compression_ratio: int = 0  # 0: no channel compressor
    max_cav: int = 7
    # Each vehicle turns its cloud to world axes before encoding, so every map of a frame shares one
    # orientation and a partner's map moves into a receiver's grid by a translation (perception.orientation).
    align_to_world: bool = False
    communication_range: float = 70.0
    score_threshold: float = 0.2
    nms_threshold: float = 0.15
    nms_top_k: int = 1000
    max_detections: int = 100

    def __post_init__(self):
        x0, y0, z0, x1, y1, z1 = self.point_range
        if not (x0 < x1 and y0 < y1 and z0 < z1):
            raise ValueError(f"point_range must be (x_min, y_min, z_min, x_max, y_max, z_max), got "
                             f"{self.point_range}")
        if min(self.pillar_size) <= 0:
            raise ValueError(f"pillar_size must be positive, got {self.pillar_size}")
        for size, extent, axis in ((self.pillar_size[0], x1 - x0, "x"), (self.pillar_size[1], y1 - y0, "y")):
            cells = extent / size
            if abs(cells - round(cells)) > 1e-6:
                raise ValueError(f"point_range along {axis} ({extent} m) is not a whole number of pillars of "
                                 f"{size} m")
        stride = 1
        for s in self.backbone.layer_strides:
            stride *= s
        if self.grid_size[0] % stride or self.grid_size[1] % stride:
            raise ValueError(f"the pillar grid {self.grid_size} must be divisible by the backbone's total "
                             f"stride {stride}")
        if not self.anchors or sorted(a.label for a in self.anchors) != list(range(len(self.anchors))):
            raise ValueError("anchors must list one class per label 0, 1, ...")
        if self.max_cav < 1:
            raise ValueError(f"max_cav must be >= 1, got {self.max_cav}")

    @property
    def grid_size(self) -> tuple[int, int]:
        """(H, W) of the pillar grid: rows along y, columns along x."""
        x0, y0, _, x1, y1, _ = self.point_range
        return round((y1 - y0) / self.pillar_size[1]), round((x1 - x0) / self.pillar_size[0])

    @property
    def feature_size(self) -> tuple[int, int]:
        """(H, W) of the backbone's output map."""
        h, w = self.grid_size
        return h // self.backbone.out_stride, w // self.backbone.out_stride

    def in_range(self, boxes):
        """(N,) bool: which of the (N, >= 2) boxes (or points) have their x, y inside the preset's range."""
        x0, y0, _, x1, y1, _ = self.point_range
        return (boxes[:, 0] >= x0) & (boxes[:, 0] <= x1) & (boxes[:, 1] >= y0) & (boxes[:, 1] <= y1)

    def on_own_vehicle(self, xy):
        """(N,) bool: which of the (N, >= 2) points (or boxes) have their x, y on the sensor vehicle's own
        footprint ``own_vehicle`` (bounds included); none when it is None. Numpy arrays or torch tensors."""
        if self.own_vehicle is None:
            if not isinstance(xy, np.ndarray):
                import torch  # tensors only: the config itself does not load torch

                return torch.zeros(len(xy), dtype=torch.bool, device=xy.device)
            return np.zeros(len(xy), dtype=bool)
        x0, y0, x1, y1 = self.own_vehicle
        return (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)

    @property
    def num_anchors_per_cell(self) -> int:
        return sum(len(a.yaws) for a in self.anchors)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DetectorConfig:
        """Build from a plain mapping (a preset file or a checkpoint), naming unknown or missing keys."""
        data = dict(data)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown detector config keys: {sorted(unknown)}")
        try:
            anchors = tuple(AnchorClass(**_tuples(a)) for a in data.pop("anchors"))
            backbone = BackboneConfig(**_tuples(data.pop("backbone", {})))
            return cls(anchors=anchors, backbone=backbone, **_tuples(data))
        except (TypeError, KeyError) as error:
            raise ValueError(f"bad detector config: {error}") from error


def _tuples(mapping: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in mapping.items()}


def preset_names() -> list[str]:
    """Names of the shipped presets."""
    return sorted(p.name.removesuffix(".yaml") for p in resources.files("perception.configs").iterdir()
                  if p.name.endswith(".yaml"))


def load_preset(name_or_path: str | Path) -> DetectorConfig:
    """A shipped preset by name (``paper-opv2v``, ``paper-codd``, ``lite``) or a YAML file of the same form."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") and path.exists():
        text = path.read_text()
        where = str(path)
    else:
        if str(name_or_path) not in preset_names():
            raise ValueError(f"unknown preset {name_or_path!r}; shipped presets: {', '.join(preset_names())}")
        text = resources.files("perception.configs").joinpath(f"{name_or_path}.yaml").read_text()
        where = f"preset {name_or_path}"
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise ValueError(f"{where}: not valid YAML: {error}") from error
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a mapping of config keys")
    try:
        return DetectorConfig.from_dict(data)
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from error
