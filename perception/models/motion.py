"""A late map moved to the receiver's time: by the motion of the objects in it (CoBEVFlow's idea: the cells of a
partner's map that belong to a moving object move with it; the static scene needs no move, the poses align it), or
by the map's own change over time (FFNet's feature flow, to first order).

:func:`move_object_cells` takes a map, the boxes of the objects in it (in the map's frame), each object's
displacement since the capture, and returns the map with every object's cells moved: the cells of the box where
the object is now read the map where it was (bilinear), and the cells it left, read nowhere else, are emptied
(zeros: no evidence). CoBEVFlow estimates the motion with a learned flow from a partner's last messages; here it
comes from the sender's tracks of its own detections (:mod:`perception.models.tracking`), sent with the map.

:func:`extrapolate_features` takes the sender's map and its previous one (warped into the map's frame by the
sender's own motion) and extrapolates the map linearly to the receiver's time: map + steps x (map - previous).
FFNet's flow is a learned prediction of that change; here it is the finite difference of the two maps, which the
sender sends with its map (twice the values).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from perception.models.warp import bev_affine

__all__ = ["move_object_cells", "extrapolate_features", "flow_steps", "FLOW_HORIZON"]

# The oldest data (in frames) a first-order feature flow extrapolates. The difference of two maps one frame apart
# says where evidence moved over one frame; extrapolating it further only scales that difference up (the evidence
# grows where the object went a frame ago, it does not move on), which the detector reads as a confident object in
# the wrong place. Older maps are better moved by their objects' velocities (move_object_cells).
FLOW_HORIZON = 1.0


def _inside(xs: np.ndarray, ys: np.ndarray, boxes: np.ndarray, margin: float) -> np.ndarray:
    """(K, H, W) whether each cell centre lies in each box's footprint grown by ``margin`` metres a side."""
    dx = xs[None] - boxes[:, 0, None, None]
    dy = ys[None] - boxes[:, 1, None, None]
    cos, sin = np.cos(boxes[:, 6])[:, None, None], np.sin(boxes[:, 6])[:, None, None]
    along = cos * dx + sin * dy
    across = -sin * dx + cos * dy
    return ((np.abs(along) <= boxes[:, 3, None, None] / 2 + margin)
            & (np.abs(across) <= boxes[:, 4, None, None] / 2 + margin))


def move_object_cells(features: torch.Tensor, boxes: np.ndarray, shifts: np.ndarray,
                      extent: tuple[float, float, float, float], margin: float = 0.4) -> torch.Tensor:
    """``features`` (C, H, W) over ``extent = (x_min, y_min, x_max, y_max)`` metres (columns along x, rows
    along y), with the objects' ``boxes`` (K, 7) in the same frame moved by ``shifts`` (K, 2) metres: the cells of
    each moved box (grown by ``margin``) sample the map at the box's place before; the cells the boxes left are
    zeroed. Boxes that do not move leave the map as it is."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    shifts = np.asarray(shifts, dtype=np.float64).reshape(-1, 2)
    moving = np.linalg.norm(shifts, axis=1) > 1e-6
    if not moving.any():
        return features
    boxes, shifts = boxes[moving], shifts[moving]
    _, h, w = features.shape
    x_min, y_min, x_max, y_max = extent
    xs = x_min + (np.arange(w) + 0.5) * (x_max - x_min) / w
    ys = y_min + (np.arange(h) + 0.5) * (y_max - y_min) / h
    grid_x, grid_y = np.meshgrid(xs, ys)  # (H, W)
    moved = boxes.copy()
    moved[:, :2] += shifts
    before = _inside(grid_x, grid_y, boxes, margin).any(axis=0)
    now = _inside(grid_x, grid_y, moved, margin)  # (K, H, W)
    # Each cell of a moved box reads where it was (the last box wins where two overlap).
    source_x, source_y = grid_x.copy(), grid_y.copy()
    for k in range(len(moved)):
        source_x[now[k]] = grid_x[now[k]] - shifts[k, 0]
        source_y[now[k]] = grid_y[now[k]] - shifts[k, 1]
    grid = np.stack([(source_x - x_min) / (x_max - x_min) * 2 - 1, (source_y - y_min) / (y_max - y_min) * 2 - 1],
                    axis=-1)
    sampled = F.grid_sample(features[None].float(), torch.as_tensor(grid[None], dtype=torch.float32,
                                                                    device=features.device),
                            mode="bilinear", padding_mode="zeros", align_corners=False)[0]
    covered = now.any(axis=0)
    out = features.clone()
    target = torch.as_tensor(covered, device=features.device)
    out[:, target] = sampled[:, target].to(features.dtype)
    left = torch.as_tensor(before & ~covered, device=features.device)
    out[:, left] = 0
    return out


def extrapolate_features(now: torch.Tensor, before: torch.Tensor, now_from_before: np.ndarray, steps: float,
                         extent: tuple[float, float, float, float]) -> torch.Tensor:
    """``now`` (C, H, W) plus ``steps`` times its change since ``before`` (the same sender's map one frame earlier,
    warped into ``now``'s frame by the (4, 4) ``now_from_before``; no change where it did not see): the map
    extrapolated ``steps`` frames ahead, never below ``now``'s smallest value (a map of ReLU outputs stays >= 0)."""
    if now.shape != before.shape or now.ndim != 3:
        raise ValueError(f"now and before must be (C, H, W) maps of one shape, got {tuple(now.shape)} and "
                         f"{tuple(before.shape)}")
    current = now.float()
    # grid_sample, not warp's exact-copy sampling (several times slower): rounding in a finite difference is noise.
    c, h, w = now.shape
    theta = torch.as_tensor(bev_affine(now_from_before, extent), dtype=torch.float32, device=now.device)
    grid = F.affine_grid(theta, [1, c, h, w], align_corners=False)
    inside = (grid.abs() <= 1 + 1e-6).all(dim=-1)[0]  # the cell centre falls in the previous map
    warped = F.grid_sample(before[None].float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]
    flow = torch.sub(current, warped, out=warped).mul_(inside)  # in place: four passes over the map in all
    return torch.add(current, flow, alpha=float(steps)).clamp_min_(float(current.min())).to(now.dtype)


def flow_steps(age_ms: float, interval_ms: float) -> float | None:
    """Frames to extrapolate data ``age_ms`` old by a flow over ``interval_ms``: the age in frames, or None past
    :data:`FLOW_HORIZON` (too old for the flow)."""
    if interval_ms <= 0 or age_ms < 0:
        raise ValueError(f"need interval_ms > 0 and age_ms >= 0, got {interval_ms} and {age_ms}")
    steps = age_ms / interval_ms
    return steps if steps <= FLOW_HORIZON + 1e-9 else None
