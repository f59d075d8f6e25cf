"""What one time step of the world holds: the connected vehicles (pose, LiDAR cloud, speed) and the
objects around them (boxes in the world frame, classes, ids, and how many LiDAR points each vehicle got
on each object). Every source (highway-env traffic, replayed datasets) yields these.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from perception.utils.geometry import as_pose, invert_pose, transform_boxes

__all__ = ["CAV", "Objects", "Frame", "VEHICLE", "PEDESTRIAN", "CLASS_NAMES"]

VEHICLE, PEDESTRIAN = 0, 1
CLASS_NAMES = {VEHICLE: "vehicle", PEDESTRIAN: "pedestrian"}


def _array(value, name: str, dtype, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a finite array of ``dtype`` and ``shape`` (None: any size); ValueError names the field."""
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be an array") from error
    if raw.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be numeric, got dtype {raw.dtype}")
    if raw.size == 0 and raw.ndim < len(shape):
        raw = raw.reshape(tuple(0 if s is None else s for s in shape))
    if raw.ndim != len(shape) or any(s is not None and s != got for s, got in zip(shape, raw.shape, strict=True)):
        wanted = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {wanted}, got {raw.shape}")
    if raw.dtype.kind == "f" and not np.all(np.isfinite(raw)):
        raise ValueError(f"{name} contains NaN or infinite values")
    if np.dtype(dtype).kind in "iu" and raw.dtype.kind == "f" and np.any(raw != np.round(raw)):
        raise ValueError(f"{name} must hold integers")
    array = np.ascontiguousarray(raw, dtype=dtype)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class CAV:
    """A connected vehicle: its LiDAR's ``world_from_sensor`` pose, its cloud in the sensor frame,
    its speed in m/s, and the id of its own box in :class:`Objects` (None if it has none)."""

    id: str
    pose: np.ndarray
    points: np.ndarray
    speed: float = 0.0
    object_id: int | None = None

    def __post_init__(self):
        if not isinstance(self.id, str) or not self.id:
            raise ValueError(f"CAV.id must be a non-empty string, got {self.id!r}")
        pose = as_pose(self.pose, f"CAV {self.id}: pose").copy()
        pose.setflags(write=False)
        object.__setattr__(self, "pose", pose)
        object.__setattr__(self, "points", _array(self.points, f"CAV {self.id}: points", np.float32, (None, 4)))
        if not np.isfinite(self.speed):
            raise ValueError(f"CAV {self.id}: speed must be finite, got {self.speed}")
        object.__setattr__(self, "speed", float(self.speed))
        if self.object_id is not None:
            object.__setattr__(self, "object_id", int(self.object_id))


@dataclass(frozen=True, eq=False)
class Objects:
    """Objects of one frame: ``boxes`` (M, 7) in the world frame, ``classes`` (M,) (0 vehicle, 1
    pedestrian), ``ids`` (M,) stable across frames, and ``num_points`` (M, n_cavs): LiDAR points each CAV
    got on each object, columns in the order of :attr:`Frame.cavs`."""

    boxes: np.ndarray
    classes: np.ndarray
    ids: np.ndarray
    num_points: np.ndarray

    def __post_init__(self):
        boxes = _array(self.boxes, "Objects.boxes", np.float64, (None, 7))
        if np.any(boxes[:, 3:6] < 0):
            raise ValueError("Objects.boxes has negative sizes")
        m = len(boxes)
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "classes", _array(self.classes, "Objects.classes", np.int64, (m,)))
        ids = _array(self.ids, "Objects.ids", np.int64, (m,))
        if len(np.unique(ids)) != m:
            raise ValueError("Objects.ids must be unique")
        object.__setattr__(self, "ids", ids)
        num_points = _array(self.num_points, "Objects.num_points", np.int64, (m, None))
        if np.any(num_points < 0):
            raise ValueError("Objects.num_points must be >= 0")
        object.__setattr__(self, "num_points", num_points)

    def __len__(self) -> int:
        return len(self.boxes)

    @property
    def visible(self) -> np.ndarray:
        """(M,) whether any CAV got at least one LiDAR point on the object."""
        return self.num_points.sum(axis=1) > 0

    @classmethod
    def empty(cls, n_cavs: int = 0) -> Objects:
        return cls(np.zeros((0, 7)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, n_cavs)))


@dataclass(frozen=True, eq=False)
class Frame:
    """One time step: a timestamp in seconds, the CAVs by id (insertion order is the column order of
    ``objects.num_points``), and the objects."""

    timestamp: float
    cavs: dict[str, CAV]
    objects: Objects = field(default_factory=Objects.empty)

    def __post_init__(self):
        if not np.isfinite(self.timestamp):
            raise ValueError(f"Frame.timestamp must be finite, got {self.timestamp}")
        object.__setattr__(self, "timestamp", float(self.timestamp))
        for key, cav in self.cavs.items():
            if not isinstance(cav, CAV) or cav.id != key:
                raise ValueError(f"Frame.cavs[{key!r}] must be a CAV whose id is {key!r}")
        if not isinstance(self.objects, Objects):
            raise ValueError("Frame.objects must be an Objects")
        if self.objects.num_points.shape[1] != len(self.cavs):
            if len(self.objects) or self.objects.num_points.shape[1]:
                raise ValueError(f"Frame.objects.num_points has {self.objects.num_points.shape[1]} columns for "
                                 f"{len(self.cavs)} CAVs")
            object.__setattr__(self, "objects", Objects.empty(len(self.cavs)))

    @property
    def cav_ids(self) -> list[str]:
        return list(self.cavs)

    def ground_truths(self, x_range: tuple[float, float] = (-140.8, 140.8),
                      y_range: tuple[float, float] = (-40.0, 40.0)) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """:meth:`ground_truth` of every CAV, in the order of :attr:`cavs`, with one batched transform."""
        if not self.cavs:
            return []
        poses = np.stack([cav.pose for cav in self.cavs.values()])
        in_frames = transform_boxes(self.objects.boxes, invert_pose(poses))  # (n, M, 7)
        out = []
        for cav, boxes in zip(self.cavs.values(), in_frames, strict=True):
            keep = (self.objects.visible
                    & (boxes[:, 0] >= x_range[0]) & (boxes[:, 0] <= x_range[1])
                    & (boxes[:, 1] >= y_range[0]) & (boxes[:, 1] <= y_range[1]))
            if cav.object_id is not None:
                keep &= self.objects.ids != cav.object_id
            out.append((boxes[keep], self.objects.classes[keep], self.objects.ids[keep]))
        return out

    def ground_truth(self, cav_id: str, x_range: tuple[float, float] = (-140.8, 140.8),
                     y_range: tuple[float, float] = (-40.0, 40.0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The objects a receiver is scored on, in its sensor frame: centre inside its evaluation range, at
        least one LiDAR point from any CAV (the OPV2V convention), and not the receiver itself. Returns
        boxes (K, 7), classes (K,), ids (K,)."""
        if cav_id not in self.cavs:
            raise KeyError(f"no CAV {cav_id!r} in this frame; CAVs are {self.cav_ids}")
        cav = self.cavs[cav_id]
        boxes = transform_boxes(self.objects.boxes, invert_pose(cav.pose))
        keep = (self.objects.visible
                & (boxes[:, 0] >= x_range[0]) & (boxes[:, 0] <= x_range[1])
                & (boxes[:, 1] >= y_range[0]) & (boxes[:, 1] <= y_range[1]))
        if cav.object_id is not None:
            keep &= self.objects.ids != cav.object_id
        return boxes[keep], self.objects.classes[keep], self.objects.ids[keep]
