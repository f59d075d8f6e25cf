"""Maps in a shared orientation (issue 12): a preset with ``align_to_world`` has every vehicle turn its cloud
about its own sensor to the world's axes before encoding it.

Why: a warp moves a sender's cells into the receiver's grid, but what the channels say about direction (a
car's heading, which side of it the points lie on) stays in the sender's frame, so a head reading a map
turned by a quarter turn finds the car with its yaw off by 90 degrees. With every map in world axes a
partner's map reaches a receiver by a translation only (up to localisation error), and every channel
describes headings in one frame. Each vehicle still encodes once per frame, whoever asks for its map.

A vehicle's *map frame* is its sensor frame turned by its heading ``h`` (the yaw of its
``world_from_sensor`` pose): ``map_from_sensor = R_z(h)``. Headings of zero (``None`` below) leave every map
in its sensor frame, as presets without ``align_to_world`` do.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from perception.config import DetectorConfig
from perception.geometry import as_pose, relative, transform_boxes

__all__ = ["headings", "map_from_sensor", "to_map_frame", "from_map_frame", "maps_relative", "into_map_frames",
           "turn_clouds"]


def headings(poses) -> np.ndarray:
    """(n,) yaw in radians of each ``(n, 4, 4)`` pose: the angle its forward axis makes with the x axis."""
    poses = as_pose(poses, "poses").reshape(-1, 4, 4)
    return np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def map_from_sensor(angles) -> np.ndarray:
    """(n, 4, 4) turns about z by ``angles`` (radians): the map frame from the sensor frame."""
    angles = np.asarray(angles, dtype=np.float64).reshape(-1)
    turn = np.zeros((len(angles), 4, 4))
    turn[:, 0, 0] = turn[:, 1, 1] = np.cos(angles)
    turn[:, 1, 0] = np.sin(angles)
    turn[:, 0, 1] = -turn[:, 1, 0]
    turn[:, 2, 2] = turn[:, 3, 3] = 1.0
    return turn


def into_map_frames(config: DetectorConfig, clouds: Sequence[torch.Tensor], angles: np.ndarray | None
                    ) -> list[torch.Tensor]:
    """What the pillar encoder takes: each cloud without its vehicle's own footprint (``config.own_vehicle``,
    a box of the sensor frame, so removed before the turn), turned by its angle into its map frame; the clouds
    as they are when ``angles`` is None (the encoder then removes the footprint itself)."""
    if angles is None:
        return list(clouds)
    if config.own_vehicle is not None:
        clouds = [cloud[~config.on_own_vehicle(cloud)] for cloud in clouds]
    return turn_clouds(clouds, angles)


def turn_clouds(clouds: Sequence[torch.Tensor], angles: np.ndarray | None) -> list[torch.Tensor]:
    """Each ``(N, >= 3)`` cloud turned about its sensor by its angle (radians) into its map frame; the clouds
    themselves when ``angles`` is None."""
    if angles is None:
        return list(clouds)
    out = []
    for cloud, turn in zip(clouds, map_from_sensor(angles), strict=True):
        rotation = torch.as_tensor(turn[:2, :2], dtype=cloud.dtype, device=cloud.device)
        moved = cloud.clone()
        moved[:, :2] = cloud[:, :2] @ rotation.T
        out.append(moved)
    return out


def to_map_frame(boxes: np.ndarray, angle: float | None) -> np.ndarray:
    """``(M, 7)`` boxes from a vehicle's sensor frame into its map frame (turned by ``angle``)."""
    return boxes if angle is None else transform_boxes(boxes, map_from_sensor(angle)[0])


def from_map_frame(boxes: np.ndarray, angle: float | None) -> np.ndarray:
    """``(M, 7)`` boxes from a vehicle's map frame back into its sensor frame."""
    return boxes if angle is None else transform_boxes(boxes, map_from_sensor(-angle)[0])


def maps_relative(poses: np.ndarray, angles: np.ndarray | None, receivers: Sequence[int],
                  senders: Sequence[int]) -> np.ndarray:
    """(B, 4, 4) ``receiver_map_from_sender_map`` for each (receiver, sender) pair of vehicle indices, from
    the ``world_from_sensor`` ``poses`` and the angles each map was turned by (None: sensor frames)."""
    out = np.stack([relative(poses[r], poses[s]) for r, s in zip(receivers, senders, strict=True)])
    if angles is None:
        return out
    angles = np.asarray(angles, dtype=np.float64)
    return map_from_sensor(angles[list(receivers)]) @ out @ map_from_sensor(-angles[list(senders)])
