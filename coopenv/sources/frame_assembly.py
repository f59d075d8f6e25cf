"""Turn one time step of a scene into a :class:`~perception.datasets.scene.Frame`: object boxes, the vehicles that carry
LiDARs, static meshes, and a :class:`~coopenv.lidar.LidarSimulator` that scans them. Knows nothing of where
the scene comes from (highway-env or otherwise).

Each carrier's LiDAR sits above its box centre at the sensor's mount height, or just above a taller roof.
Every sensor of the frame is cast in one call against the boxes any sensor could reach (objects and statics);
the points that land on each object give ``Objects.num_points``, and a sensor never sees its own vehicle.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from coopenv.lidar import LidarSimulator
from perception.datasets.scene import CAV, VEHICLE, Frame, Objects
from perception.utils.geometry import pose_matrix
from perception.utils.validation import as_float_array

__all__ = ["REFLECTIVITY", "Carrier", "lidar_poses", "boxes_in_reach", "assemble_frame"]

# LiDAR reflectivity by kind: objects by class (vehicle, pedestrian), statics by the kind their layout gives.
REFLECTIVITY = {"vehicle": 0.6, "pedestrian": 0.4, "building": 0.35, "furniture": 0.5, "vegetation": 0.3}


class Carrier(NamedTuple):
    """A CAV of the frame: its id, its row among the object boxes (its own box), and its speed (m/s)."""

    name: str
    row: int
    speed: float


def lidar_poses(lidar: LidarSimulator, boxes: np.ndarray) -> np.ndarray:
    """(K, 4, 4) LiDAR poses for the carriers' (K, 7) boxes: above each box centre at the mount height, or
    0.2 m above a taller roof."""
    height = np.maximum(lidar.mount_height, boxes[:, 5] + 0.2)
    return pose_matrix(boxes[:, 0], boxes[:, 1], height, yaw=boxes[:, 6])


def boxes_in_reach(lidar: LidarSimulator, boxes: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Sorted indices of the boxes that any sensor could reach (centre within range plus the box's reach)."""
    if len(poses) == 0:
        return np.zeros(0, dtype=np.int64)
    reach = lidar.max_range + 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
    gap = np.linalg.norm(boxes[None, :, :2] - poses[:, None, :2, 3], axis=2)
    return np.flatnonzero(np.any(gap <= reach, axis=0))


def assemble_frame(timestamp: float, boxes, classes, ids, carriers: Sequence[Carrier], static_boxes,
                   static_reflectivity, lidar: LidarSimulator, rng: np.random.Generator) -> Frame:
    """The frame at ``timestamp``: objects ``boxes`` (M, 7) in the world frame with their ``classes`` and
    ``ids`` (M,), scanned by the LiDAR of each of the ``carriers`` (in that order: the frame's CAVs) among the
    ``static_boxes`` (S, 7) of ``static_reflectivity`` (S,); ``rng`` draws the LiDAR's noise."""
    boxes = _rows(as_float_array(boxes, "boxes", (7,)), "boxes", 2)
    static_boxes = _rows(as_float_array(static_boxes, "static_boxes", (7,)), "static_boxes", 2)
    classes, ids = np.asarray(classes), np.asarray(ids)
    static_reflectivity = _rows(as_float_array(static_reflectivity, "static_reflectivity", ()), "static_reflectivity",
                                1)
    for name, array, length in (("classes", classes, len(boxes)), ("ids", ids, len(boxes)),
                                ("static_reflectivity", static_reflectivity, len(static_boxes))):
        if array.shape != (length,):
            raise ValueError(f"{name} must have shape ({length},), got {array.shape}")
    if not isinstance(lidar, LidarSimulator):
        raise ValueError(f"lidar must be a LidarSimulator, got {type(lidar).__name__}")
    rows = np.array([carrier.row for carrier in carriers], dtype=int)
    if np.any((rows < 0) | (rows >= len(boxes))):
        raise ValueError(f"carriers' rows must index the {len(boxes)} boxes, got {rows.tolist()}")

    poses = lidar_poses(lidar, boxes[rows]) if len(rows) else np.zeros((0, 4, 4))
    all_boxes = np.vstack([boxes, static_boxes])
    reflectivity = np.r_[np.where(classes == VEHICLE, REFLECTIVITY["vehicle"], REFLECTIVITY["pedestrian"]),
                         static_reflectivity]
    near = boxes_in_reach(lidar, all_boxes, poses)
    scans = lidar.scan_many(poses, all_boxes[near], own_boxes=np.searchsorted(near, rows),
                            reflectivity=reflectivity[near], rng=rng)
    num_points = np.zeros((len(boxes), len(carriers)), dtype=np.int64)
    for column, scan in enumerate(scans):
        counts = np.zeros(len(all_boxes), dtype=np.int64)
        counts[near] = scan.counts(len(near))
        num_points[:, column] = counts[: len(boxes)]
    cavs = {}
    for carrier, pose, scan in zip(carriers, poses, scans, strict=True):
        cavs[carrier.name] = CAV(carrier.name, pose, scan.points, speed=float(carrier.speed),
                                 object_id=int(ids[carrier.row]))
    return Frame(timestamp, cavs, Objects(boxes, classes, ids, num_points))


def _rows(array: np.ndarray, name: str, ndim: int) -> np.ndarray:
    if array.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {array.shape}")
    return array
