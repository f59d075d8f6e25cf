"""Detector configuration: a frozen dataclass per part, loaded from the YAML presets in ``configs/``.

A preset fixes the sensor range, the pillar grid, the backbone, the anchors and post-processing; the fusion
model is chosen separately by name. ``paper-opv2v`` reproduces the AdaFusion paper's models (parameter
counts of its Table 1), ``paper-codd`` the same on CODD's height range, ``lite`` is sized for CPUs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from perception.utils.io import read_yaml
from perception.utils.validation import flag, integer, positive_number, real_number, real_numbers

__all__ = ["AnchorClass", "BackboneConfig", "DetectorConfig", "load_preset", "preset_names", "MAX_GRID_CELLS",
           "MAX_CHANNELS", "MAX_BLOCKS", "MAX_BACKBONE_WEIGHTS", "MAX_ANCHORS", "SIZE_BOUNDS"]

# Bounds on every size a preset or a stranger's checkpoint sets, checked before any tensor is made: far above the
# shipped presets (paper-opv2v: 704 x 200 pillars, 256 filters, 3 blocks of up to 8 convs, 2 yaws), far below
# what would take gigabytes to build.
MAX_GRID_CELLS = 1 << 22  # pillars of the BEV grid: 2048 x 2048; paper-opv2v has 704 x 200
MAX_CHANNELS = 2048  # any layer's channels (pfn, filters, upsampling, shrink); paper-opv2v's widest has 384
MAX_BLOCKS = 8  # blocks of the backbone pyramid; the presets have 3
MAX_BACKBONE_WEIGHTS = 1 << 26  # 64 M weights (256 MB in float32) of backbone, shrink and head; paper-opv2v: 7.3 M
MAX_ANCHORS = 1 << 22  # anchors of the output map (cells x yaws x classes, 56 bytes each); paper-opv2v has 70400
MAX_ANCHOR_CLASSES, MAX_YAWS = 64, 64  # the presets have 2 classes of 2 yaws
# (low, high) of each integer field, by its name in the YAML presets and in a checkpoint's config.
SIZE_BOUNDS = {"max_points_per_pillar": (1, 4096), "max_pillars_train": (1, MAX_GRID_CELLS),
               "max_pillars_test": (1, MAX_GRID_CELLS), "pfn_channels": (1, MAX_CHANNELS),
               "shrink_channels": (0, MAX_CHANNELS), "compression_ratio": (0, MAX_CHANNELS), "max_cav": (1, 256),
               "nms_top_k": (1, 1 << 20), "max_detections": (1, 1 << 16),
               "layer_nums": (0, 64), "layer_strides": (1, 64), "num_filters": (1, MAX_CHANNELS),
               "upsample_strides": (1, 64), "num_upsample_filters": (1, MAX_CHANNELS)}
PRESETS_DIR = Path(str(resources.files("perception.configs")))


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
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"anchor class name must be a non-empty string, got {self.name!r}")
        where = f"anchor class {self.name!r}"
        _set(self, "label", integer(self.label, f"{where} label"))
        _set(self, "size", _positive_numbers(self.size, f"{where} size", 3))
        _set(self, "z", real_number(self.z, f"{where} z"))
        if isinstance(self.yaws, list | tuple) and len(self.yaws) > MAX_YAWS:
            raise ValueError(f"{where} yaws: at most {MAX_YAWS}, got {len(self.yaws)}")
        _set(self, "yaws", real_numbers(self.yaws, f"{where} yaws"))
        _set(self, "positive", real_number(self.positive, f"{where} positive", 0.0, 1.0))
        _set(self, "negative", real_number(self.negative, f"{where} negative", 0.0, self.positive))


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
        for key in (f.name for f in dataclasses.fields(self)):
            value = getattr(self, key)
            if isinstance(value, list | tuple) and len(value) > MAX_BLOCKS:
                raise ValueError(f"backbone.{key}: at most {MAX_BLOCKS} blocks, got {len(value)}")
            _set(self, key, _integers(value, f"backbone.{key}", *SIZE_BOUNDS[key]))
        lengths = {len(v) for v in dataclasses.astuple(self)}
        if len(lengths) != 1:
            raise ValueError(f"backbone lists must have equal lengths, got {dataclasses.asdict(self)}")
        if self.weights_at_least(1) > MAX_BACKBONE_WEIGHTS:
            raise ValueError(f"backbone: its convolutions need more than {MAX_BACKBONE_WEIGHTS} weights "
                             f"({self.weights_at_least(1)} from one input channel); fewer or thinner layers")
        strides = [math.prod(self.layer_strides[:k + 1]) / up for k, up in enumerate(self.upsample_strides)]
        if len(set(strides)) != 1 or strides[0] != int(strides[0]):
            raise ValueError(f"backbone.upsample_strides {self.upsample_strides} must bring every block of "
                             f"layer_strides {self.layer_strides} to one whole stride, got {strides}")

    def weights_at_least(self, in_channels: int) -> int:
        """Weights of the pyramid's convolutions and deconvolutions from ``in_channels`` (biases and norms aside):
        what building it allocates at the least, computed before it is built."""
        total, previous = 0, in_channels
        for layers, filters, up, up_filters in zip(self.layer_nums, self.num_filters, self.upsample_strides,
                                                   self.num_upsample_filters, strict=True):
            total += 9 * filters * (previous + layers * filters) + up * up * filters * up_filters
            previous = filters
        return total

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
    # orientation and a partner's map moves into a receiver's grid by a translation (perception.models.orientation).
    align_to_world: bool = False
    # With align_to_world, each map is centred on the nearest point of a world lattice of this many metres
    # (the fused map's cell), so maps at exact poses move by whole cells and are copied exactly; 0: centred on
    # the sensor.
    map_lattice: float = 0.0
    communication_range: float = 70.0
    score_threshold: float = 0.2
    nms_threshold: float = 0.15
    nms_top_k: int = 1000
    max_detections: int = 100

    def __post_init__(self):
        self._check_types()
        x0, y0, z0, x1, y1, z1 = self.point_range
        if not (x0 < x1 and y0 < y1 and z0 < z1):
            raise ValueError(f"point_range must be (x_min, y_min, z_min, x_max, y_max, z_max), got "
                             f"{self.point_range}")
        if self.own_vehicle is not None and not (self.own_vehicle[0] < self.own_vehicle[2]
                                                 and self.own_vehicle[1] < self.own_vehicle[3]):
            raise ValueError(f"own_vehicle must be (x_min, y_min, x_max, y_max) or None, got {self.own_vehicle}")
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
        if self.grid_size[0] * self.grid_size[1] > MAX_GRID_CELLS:
            raise ValueError(f"the pillar grid {self.grid_size} has more than {MAX_GRID_CELLS} cells: point_range "
                             "too wide or pillar_size too small")
        if not self.anchors or sorted(a.label for a in self.anchors) != list(range(len(self.anchors))):
            raise ValueError("anchors must list one class per label 0, 1, ...")
        cells = self.feature_size[0] * self.feature_size[1]
        if self.num_anchors_per_cell * cells > MAX_ANCHORS:
            raise ValueError(f"anchors: {self.num_anchors_per_cell} per cell of the {self.feature_size} output map "
                             f"make more than {MAX_ANCHORS} anchors")
        if self.weights_at_least() > MAX_BACKBONE_WEIGHTS:
            raise ValueError(f"pfn_channels, backbone, shrink_channels and anchors: their layers would need "
                             f"{self.weights_at_least()} weights, more than {MAX_BACKBONE_WEIGHTS}")
        compressed = (self.backbone.out_channels, *([self.shrink_channels] if self.shrink_channels else []))
        if self.compression_ratio and any(c % self.compression_ratio for c in compressed):
            raise ValueError(f"compression_ratio {self.compression_ratio} must divide the channels it compresses "
                             f"(the backbone's {self.backbone.out_channels}, shrink_channels "
                             f"{self.shrink_channels}), or be 0")

    def _check_types(self) -> None:
        """Check every field's type and range, naming the key, and store lists as tuples and numbers as floats."""
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty string, got {self.name!r}")
        _set(self, "point_range", real_numbers(self.point_range, "point_range", 6))
        _set(self, "pillar_size", _positive_numbers(self.pillar_size, "pillar_size", 2))
        if not isinstance(self.anchors, tuple | list) or not all(isinstance(a, AnchorClass) for a in self.anchors):
            raise ValueError(f"anchors must be a list of AnchorClass, got {self.anchors!r}")
        if len(self.anchors) > MAX_ANCHOR_CLASSES:
            raise ValueError(f"anchors: at most {MAX_ANCHOR_CLASSES} classes, got {len(self.anchors)}")
        _set(self, "anchors", tuple(self.anchors))
        if not isinstance(self.backbone, BackboneConfig):
            raise ValueError(f"backbone must be a BackboneConfig, got {self.backbone!r}")
        if self.own_vehicle is not None:
            _set(self, "own_vehicle", real_numbers(self.own_vehicle, "own_vehicle", 4))
        for key in ("max_points_per_pillar", "max_pillars_train", "max_pillars_test", "pfn_channels", "shrink_channels",
                    "compression_ratio", "max_cav", "nms_top_k", "max_detections"):
            _set(self, key, _bounded_integer(getattr(self, key), key, *SIZE_BOUNDS[key]))
        _set(self, "align_to_world", flag(self.align_to_world, "align_to_world"))
        _set(self, "map_lattice", real_number(self.map_lattice, "map_lattice", 0.0, math.inf))
        if self.map_lattice and not self.align_to_world:
            raise ValueError("map_lattice needs align_to_world: only maps in world axes share a lattice")
        _set(self, "communication_range", positive_number(self.communication_range, "communication_range"))
        for key in ("score_threshold", "nms_threshold"):
            _set(self, key, real_number(getattr(self, key), key, 0.0, 1.0))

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

    def weights_at_least(self) -> int:
        """Weights the backbone, the shrink header and the anchor head of any fusion model need at the least (the
        fusion model's own aside), computed from the sizes before anything is built."""
        out, shrink = self.backbone.out_channels, self.shrink_channels
        head = 8 * self.num_anchors_per_cell * min(out, shrink or out)
        return self.backbone.weights_at_least(self.pfn_channels) + shrink * (out + 9 * shrink) + head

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
        anchors, backbone = data.pop("anchors", None), data.pop("backbone", {})
        if not isinstance(anchors, list | tuple) or not all(isinstance(a, dict) for a in anchors):
            raise ValueError(f"anchors must be a list of mappings, one per class, got {anchors!r}")
        if not isinstance(backbone, dict):
            raise ValueError(f"backbone must be a mapping, got {backbone!r}")
        try:
            anchors = tuple(AnchorClass(**_tuples(a)) for a in anchors)
            return cls(anchors=anchors, backbone=BackboneConfig(**_tuples(backbone)), **_tuples(data))
        except TypeError as error:
            raise ValueError(f"bad detector config: {error}") from error


def _tuples(mapping: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in mapping.items()}


def _set(config, key: str, value) -> None:
    """Store a checked field of a frozen dataclass."""
    object.__setattr__(config, key, value)


def _bounded_integer(value, name: str, low: int, high: int) -> int:
    """``value`` as an int, after checking that it is an integer from ``low`` to ``high`` (a size bound)."""
    number = integer(value, name, low)
    if number > high:
        raise ValueError(f"{name} must be an integer from {low} to {high}, got {number}")
    return number


def _integers(value, name: str, low: int, high: int) -> tuple[int, ...]:
    """``value``, a non-empty list or tuple of integers from ``low`` to ``high``, as a tuple of ints."""
    if not isinstance(value, list | tuple) or not value:
        raise ValueError(f"{name} must be a list of one or more integers, got {value!r}")
    return tuple(_bounded_integer(v, f"{name}[{k}]", low, high) for k, v in enumerate(value))


def _positive_numbers(value, name: str, length: int) -> tuple[float, ...]:
    """``value``, a list or tuple of ``length`` finite numbers > 0, as a tuple of floats."""
    return tuple(positive_number(v, f"{name}[{k}]") for k, v in enumerate(real_numbers(value, name, length)))


def preset_names() -> list[str]:
    """Names of the shipped presets."""
    return sorted(p.name.removesuffix(".yaml") for p in PRESETS_DIR.iterdir() if p.name.endswith(".yaml"))


def load_preset(name_or_path: str | Path) -> DetectorConfig:
    """A shipped preset by name (``paper-opv2v``, ``paper-codd``, ``lite``) or a YAML file of the same form,
    read within :func:`perception.utils.io.read_yaml`'s bounds; ``ValueError`` naming the file and the bad key."""
    path = Path(name_or_path)
    if not (path.suffix in (".yaml", ".yml") and path.exists()):
        if str(name_or_path) not in preset_names():
            raise ValueError(f"unknown preset {name_or_path!r}; shipped presets: {', '.join(preset_names())}")
        path = PRESETS_DIR / f"{name_or_path}.yaml"
    data = read_yaml(path)  # its errors name the file
    try:
        return DetectorConfig.from_dict(data)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from error
