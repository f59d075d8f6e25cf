"""Poses and frame conversions.

A pose is a 4x4 float64 ``world_from_sensor`` matrix in the internal right-handed frame (x forward, y left,
z up; metres, radians). Rotations compose as ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``. CARLA and Unreal Engine
data are left-handed (y to the right): readers convert them here, at the boundary, and writers convert back.
"""

from __future__ import annotations

import numpy as np

from perception.utils.validation import as_float_array

__all__ = [
    "pose_matrix",
    "pose_to_xyzrpy",
    "invert_pose",
    "invert_trusted",
    "relative",
    "transform_points",
    "transform_boxes",
    "transform_boxes_trusted",
    "wrap_angle",
    "carla_matrix",
    "pose_from_carla",
    "pose_to_carla",
    "points_from_left_handed",
    "points_to_left_handed",
    "boxes_from_left_handed",
    "boxes_to_left_handed",
]

_FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])
_ROTATION_TOLERANCE = 1e-5
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_IDENTITY = np.eye(3)


def as_pose(pose, name: str = "pose") -> np.ndarray:
    """Validate a (..., 4, 4) rigid transform and return it as float64."""
    pose = as_float_array(pose, name, (4, 4))
    if np.abs(pose[..., 3, :] - _LAST_ROW).max(initial=0.0) > _ROTATION_TOLERANCE:
        raise ValueError(f"{name} must have a last row of [0, 0, 0, 1]")
    r = pose[..., :3, :3]
    gram = r @ np.swapaxes(r, -1, -2)
    # det(R) by cofactors: cheaper than linalg.det or cross for small stacks of 3x3 matrices.
    det = (r[..., 0, 0] * (r[..., 1, 1] * r[..., 2, 2] - r[..., 1, 2] * r[..., 2, 1])
           - r[..., 0, 1] * (r[..., 1, 0] * r[..., 2, 2] - r[..., 1, 2] * r[..., 2, 0])
           + r[..., 0, 2] * (r[..., 1, 0] * r[..., 2, 1] - r[..., 1, 1] * r[..., 2, 0]))
    if np.abs(gram - _IDENTITY).max(initial=0.0) > _ROTATION_TOLERANCE or np.any(det <= 0):
        raise ValueError(f"{name} must hold a proper rotation (orthonormal, determinant +1)")
    return pose


def wrap_angle(angle):
    """Wrap angles in radians to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def pose_matrix(x=0.0, y=0.0, z=0.0, roll=0.0, pitch=0.0, yaw=0.0) -> np.ndarray:
    """Build ``world_from_sensor`` from a position and roll / pitch / yaw in radians; arguments broadcast."""
    values = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, z, roll, pitch, yaw)))
    for name, value in zip(("x", "y", "z", "roll", "pitch", "yaw"), values, strict=True):
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{name} contains NaN or infinite values")
    x, y, z, roll, pitch, yaw = values
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    pose = np.zeros(x.shape + (4, 4))
    pose[..., 0, 0] = cy * cp
    pose[..., 0, 1] = cy * sp * sr - sy * cr
    pose[..., 0, 2] = cy * sp * cr + sy * sr
    pose[..., 1, 0] = sy * cp
    pose[..., 1, 1] = sy * sp * sr + cy * cr
    pose[..., 1, 2] = sy * sp * cr - cy * sr
    pose[..., 2, 0] = -sp
    pose[..., 2, 1] = cp * sr
    pose[..., 2, 2] = cp * cr
    pose[..., 0, 3] = x
    pose[..., 1, 3] = y
    pose[..., 2, 3] = z
    pose[..., 3, 3] = 1.0
    return pose


def pose_to_xyzrpy(pose) -> np.ndarray:
    """Decompose poses into ``(..., 6)`` arrays of x, y, z, roll, pitch, yaw (radians), inverse of
    :func:`pose_matrix`. At pitch = +-90 degrees (gimbal lock) roll is set to 0."""
    pose = as_pose(pose)
    r = pose[..., :3, :3]
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    locked = np.hypot(r[..., 2, 1], r[..., 2, 2]) < 1e-9
    roll = np.where(locked, 0.0, np.arctan2(r[..., 2, 1], r[..., 2, 2]))
    yaw = np.where(
        locked,
        np.arctan2(-r[..., 0, 1], r[..., 1, 1]),
        np.arctan2(r[..., 1, 0], r[..., 0, 0]),
    )
    return np.stack([pose[..., 0, 3], pose[..., 1, 3], pose[..., 2, 3], roll, pitch, yaw], axis=-1)


def invert_pose(pose) -> np.ndarray:
    """Invert rigid transforms: ``sensor_from_world`` from ``world_from_sensor``."""
    return invert_trusted(as_pose(pose))


def invert_trusted(pose: np.ndarray) -> np.ndarray:
    """:func:`invert_pose` of float64 rigid transforms already checked (hot loops skip the checks)."""
    rotation_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    inverse = np.zeros_like(pose)
    inverse[..., :3, :3] = rotation_t
    inverse[..., :3, 3] = -(rotation_t @ pose[..., :3, 3:4])[..., 0]
    inverse[..., 3, 3] = 1.0
    return inverse


def relative(world_from_a, world_from_b) -> np.ndarray:
    """``a_from_b``: the transform taking coordinates in frame b (e.g. a sender) into frame a (a receiver)."""
    return invert_pose(as_pose(world_from_a, "world_from_a")) @ as_pose(world_from_b, "world_from_b")


def transform_points(points, a_from_b) -> np.ndarray:
    """Move ``(..., N, >=3)`` points from frame b into frame a; extra columns (intensity) pass through and
    the dtype is kept."""
    transform = as_pose(a_from_b, "a_from_b")
    dtype = points.dtype if isinstance(points, np.ndarray) and points.dtype.kind == "f" else np.float64
    points64 = as_float_array(points, "points", (None,))
    if points64.ndim < 2 or points64.shape[-1] < 3:
        raise ValueError(f"points must have shape (..., N, >=3), got {points64.shape}")
    moved = points64.copy()
    xyz = points64[..., :3]
    moved[..., :3] = xyz @ np.swapaxes(transform[..., :3, :3], -1, -2) + transform[..., None, :3, 3]
    return moved.astype(dtype, copy=False)


def transform_boxes(boxes, a_from_b) -> np.ndarray:
    """Move ``(M, 7)`` boxes ``(x, y, z, l, w, h, yaw)`` from frame b into frame a; with a stack of
    ``(..., 4, 4)`` transforms, into each of them at once: ``(..., M, 7)``.

    The centre is transformed exactly; the new yaw is the heading of the rotated forward axis in the xy
    plane (exact when the transform only turns about z, which is the case between vehicles on flat ground).
    """
    boxes = as_float_array(boxes, "boxes", (7,))
    transform = as_pose(a_from_b, "a_from_b")
    if boxes.ndim != 2:
        raise ValueError(f"boxes must have shape (M, 7), got {boxes.shape}")
    return transform_boxes_trusted(boxes, transform)


def transform_boxes_trusted(boxes: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """:func:`transform_boxes` of (M, 7) boxes and float64 rigid transforms already checked."""
    boxes = np.asarray(boxes, dtype=np.float64)
    rotation_t = np.swapaxes(transform[..., :3, :3], -1, -2)
    moved = np.empty(transform.shape[:-2] + boxes.shape)
    moved[...] = boxes
    moved[..., :3] = boxes[:, :3] @ rotation_t + transform[..., None, :3, 3]
    heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6]), np.zeros(len(boxes))], axis=1) @ rotation_t
    moved[..., 6] = wrap_angle(np.arctan2(heading[..., 1], heading[..., 0]))
    return moved


def carla_matrix(carla_pose) -> np.ndarray:
    """CARLA's own ``Transform.get_matrix()`` for ``[x, y, z, roll, yaw, pitch]`` (degrees, left-handed),
    the order OPV2V stores as ``lidar_pose``. The result is left-handed; see :func:`pose_from_carla`."""
    carla_pose = as_float_array(carla_pose, "carla_pose", (6,))
    x, y, z = carla_pose[..., 0], carla_pose[..., 1], carla_pose[..., 2]
    roll, yaw, pitch = (np.radians(carla_pose[..., i]) for i in (3, 4, 5))
    cy, sy = np.cos(yaw), np.sin(yaw)
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    matrix = np.zeros(carla_pose.shape[:-1] + (4, 4))
    matrix[..., 0, :] = np.stack([cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, x], axis=-1)
    matrix[..., 1, :] = np.stack([sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, y], axis=-1)
    matrix[..., 2, :] = np.stack([sp, -cp * sr, cp * cr, z], axis=-1)
    matrix[..., 3, 3] = 1.0
    return matrix


def pose_from_carla(carla_pose) -> np.ndarray:
    """Internal right-handed ``world_from_sensor`` from a CARLA ``[x, y, z, roll, yaw, pitch]`` in degrees.

    Mirroring y in both the world and the sensor frame (``S @ M @ S`` with ``S = diag(1, -1, 1)``) keeps
    x, z and roll, and negates y, yaw and pitch.
    """
    return _FLIP_Y @ carla_matrix(carla_pose) @ _FLIP_Y


def pose_to_carla(pose) -> np.ndarray:
    """CARLA ``[x, y, z, roll, yaw, pitch]`` (degrees, left-handed) of an internal pose; inverse of
    :func:`pose_from_carla`."""
    x, y, z, roll, pitch, yaw = np.moveaxis(pose_to_xyzrpy(pose), -1, 0)
    return np.stack([x, -y, z, np.degrees(roll), np.degrees(-yaw), np.degrees(-pitch)], axis=-1)


def _mirror_points(points) -> np.ndarray:
    points = np.array(points, copy=True)
    if points.ndim < 2 or points.shape[-1] < 3:
        raise ValueError(f"points must have shape (..., N, >=3), got {points.shape}")
    if not np.all(np.isfinite(points[..., :3])):
        raise ValueError("points contains NaN or infinite values")
    points[..., 1] = -points[..., 1]
    return points


def _mirror_boxes(boxes) -> np.ndarray:
    boxes = as_float_array(boxes, "boxes", (7,)).copy()
    boxes[..., 1] = -boxes[..., 1]
    boxes[..., 6] = wrap_angle(-boxes[..., 6])
    return boxes


def points_from_left_handed(points) -> np.ndarray:
    """Internal right-handed copy of ``(..., N, >=3)`` left-handed points: y is negated, dtype kept."""
    return _mirror_points(points)


def points_to_left_handed(points) -> np.ndarray:
    """Left-handed copy of internal points, for writers: y is negated, dtype kept."""
    return _mirror_points(points)


def boxes_from_left_handed(boxes) -> np.ndarray:
    """Internal copy of left-handed ``(M, 7)`` boxes (yaw in radians): y and yaw are negated."""
    return _mirror_boxes(boxes)


def boxes_to_left_handed(boxes) -> np.ndarray:
    """Left-handed copy of internal ``(M, 7)`` boxes, for writers: y and yaw are negated."""
    return _mirror_boxes(boxes)
