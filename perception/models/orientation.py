"""Maps in a shared orientation and on a shared lattice: a preset with ``align_to_world`` has every
vehicle turn its cloud about its own sensor to the world's axes before encoding it; with ``map_lattice`` L
as well, each map is centred on the point of a world lattice of L-metre cells nearest its sensor.

Why: a warp moves a sender's cells into the receiver's grid, but what the channels say about direction (a
car's heading, which side of it the points lie on) stays in the sender's frame, so a head reading a map
turned by a quarter turn finds the car with its yaw off by 90 degrees. With every map in world axes a
partner's map reaches a receiver by a translation only (up to localisation error), and every channel
describes headings in one frame. A translation by a fraction of a cell still has to interpolate, which
blurs single-cell peaks; on a lattice of the fused map's cell size every translation between exact poses
is a whole number of cells, which the warp copies exactly. Each vehicle still encodes once per frame.

A vehicle's *map frame* is its sensor frame turned by its heading ``h`` (the yaw of its
``world_from_sensor`` pose) and moved by ``o``, the sensor's offset from its lattice point (zero without a
lattice): ``map_from_sensor = [R_z(h) | o]``. A frame's maps are described by these ``(n, 4, 4)``
transforms (``frames`` below); None leaves every map in its sensor frame, as presets without
``align_to_world`` do.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from perception.models.config import DetectorConfig
from perception.utils.geometry import as_pose, invert_trusted, relative, transform_boxes

__all__ = ["headings", "map_from_sensor", "map_frames", "lattice_offsets", "to_map_frame", "from_map_frame",
           "maps_relative", "into_map_frames", "move_clouds"]


def headings(poses) -> np.ndarray:
    """(n,) yaw in radians of each ``(n, 4, 4)`` pose: the angle its forward axis makes with the x axis."""
    poses = as_pose(poses, "poses").reshape(-1, 4, 4)
    return np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def lattice_offsets(poses, lattice: float) -> np.ndarray:
    """(n, 2) offset of each sensor (x, y of its ``(n, 4, 4)`` pose) from the nearest point of the world lattice
    of ``lattice``-metre cells, each coordinate in [-lattice / 2, lattice / 2]; zeros for ``lattice`` 0."""
    xy = as_pose(poses, "poses").reshape(-1, 4, 4)[:, :2, 3]
    return np.zeros_like(xy) if lattice == 0 else xy - lattice * np.round(xy / lattice)


def map_from_sensor(angles, offsets=None) -> np.ndarray:
    """(n, 4, 4) map frames from sensor frames: turns about z by ``angles`` (radians), then moves by the
    (n, 2) ``offsets`` (none: no move)."""
    angles = np.asarray(angles, dtype=np.float64).reshape(-1)
    frame = np.zeros((len(angles), 4, 4))
    frame[:, 0, 0] = frame[:, 1, 1] = np.cos(angles)
    frame[:, 1, 0] = np.sin(angles)
    frame[:, 0, 1] = -frame[:, 1, 0]
    frame[:, 2, 2] = frame[:, 3, 3] = 1.0
    if offsets is not None:
        frame[:, :2, 3] = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
    return frame


def map_frames(config: DetectorConfig, poses) -> np.ndarray | None:
    """(n, 4, 4) ``map_from_sensor`` of vehicles at ``world_from_sensor`` ``poses`` under ``config``: turned to
    world axes and centred on the world lattice (``map_lattice``) when the preset aligns its maps, else None."""
    if not config.align_to_world:
        return None
    return map_from_sensor(headings(poses), lattice_offsets(poses, config.map_lattice))


def into_map_frames(config: DetectorConfig, clouds: Sequence[torch.Tensor], frames: np.ndarray | None
                    ) -> list[torch.Tensor]:
    """What the pillar encoder takes: each cloud without its vehicle's own footprint (``config.own_vehicle``,
    a box of the sensor frame, so removed before the move), moved into its map frame; the clouds as they are
    when ``frames`` is None (the encoder then removes the footprint itself)."""
    if frames is None:
        return list(clouds)
    if config.own_vehicle is not None:
        clouds = [cloud[~config.on_own_vehicle(cloud)] for cloud in clouds]
    return move_clouds(clouds, frames)


def move_clouds(clouds: Sequence[torch.Tensor], frames: np.ndarray | None) -> list[torch.Tensor]:
    """Each ``(N, >= 3)`` cloud moved in x, y by its ``(4, 4)`` map frame (a turn about z and a shift); the
    clouds themselves when ``frames`` is None."""
    if frames is None:
        return list(clouds)
    out = []
    for cloud, frame in zip(clouds, frames, strict=True):
        rotation = torch.as_tensor(frame[:2, :2], dtype=cloud.dtype, device=cloud.device)
        shift = torch.as_tensor(frame[:2, 3], dtype=cloud.dtype, device=cloud.device)
        moved = cloud.clone()
        moved[:, :2] = cloud[:, :2] @ rotation.T + shift
        out.append(moved)
    return out


def to_map_frame(boxes: np.ndarray, frame: np.ndarray | None) -> np.ndarray:
    """``(M, 7)`` boxes from a vehicle's sensor frame into its map frame ``(4, 4)`` (None: left as they are)."""
    return boxes if frame is None else transform_boxes(boxes, frame)


def from_map_frame(boxes: np.ndarray, frame: np.ndarray | None) -> np.ndarray:
    """``(M, 7)`` boxes from a vehicle's map frame ``(4, 4)`` back into its sensor frame."""
    return boxes if frame is None else transform_boxes(boxes, invert_trusted(frame))


def maps_relative(poses: np.ndarray, frames: np.ndarray | None, receivers: Sequence[int],
                  senders: Sequence[int]) -> np.ndarray:
    """(B, 4, 4) ``receiver_map_from_sender_map`` for each (receiver, sender) pair of vehicle indices, from
    the ``world_from_sensor`` ``poses`` and each map's frame (None: sensor frames)."""
    out = np.stack([relative(poses[r], poses[s]) for r, s in zip(receivers, senders, strict=True)])
    if frames is None:
        return out
    frames = np.asarray(frames, dtype=np.float64)
    return frames[list(receivers)] @ out @ invert_trusted(frames[list(senders)])
