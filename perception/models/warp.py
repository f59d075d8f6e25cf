"""Project a sender's BEV map into a receiver's grid from the two poses.

Both maps cover the same metric extent around their own sensor (the preset's range). For every receiver
cell centre we find the point it is in the sender's frame and sample the sender's map there (bilinear,
zeros outside), with ``affine_grid`` + ``grid_sample``. The affine map is built from metric coordinates, so
rotation is about the sensor origin whatever the range; cells that land on sender cell centres (whole-cell
shifts, quarter turns of a symmetric grid) are copied exactly up to float rounding. Only the BEV part of
the relative pose is used (yaw and x, y), as vehicles share the ground plane.
"""

from __future__ import annotations

import numpy as np
import torch

from perception.utils.validation import as_float_array

__all__ = ["bev_affine", "warp"]


def bev_affine(receiver_from_sender, extent: tuple[float, float, float, float]) -> np.ndarray:
    """``(B, 2, 3)`` ``affine_grid`` matrices taking receiver-normalised grid coordinates to
    sender-normalised ones, for ``(B, 4, 4)`` (or one ``(4, 4)``) ``receiver_from_sender`` transforms over a
    grid spanning ``extent = (x_min, y_min, x_max, y_max)`` metres (columns along x, rows along y)."""
    transform = as_float_array(receiver_from_sender, "receiver_from_sender", (4, 4)).reshape(-1, 4, 4)
    x_min, y_min, x_max, y_max = (float(v) for v in extent)
    if not (x_min < x_max and y_min < y_max):
        raise ValueError(f"extent must be (x_min, y_min, x_max, y_max), got {extent}")
    # sender_from_receiver in BEV: inverse of the yaw rotation and translation.
    yaw = np.arctan2(transform[:, 1, 0], transform[:, 0, 0])
    cos, sin = np.cos(yaw), np.sin(yaw)
    tx, ty = transform[:, 0, 3], transform[:, 1, 3]
    r00, r01, r10, r11 = cos, sin, -sin, cos  # R^T
    t0, t1 = -(cos * tx + sin * ty), -(-sin * tx + cos * ty)  # -R^T t
    cx, cy = (x_min + x_max) / 2, (y_min + y_max) / 2
    half_x, half_y = (x_max - x_min) / 2, (y_max - y_min) / 2
    theta = np.zeros((len(transform), 2, 3))
    theta[:, 0, 0] = r00
    theta[:, 0, 1] = r01 * half_y / half_x
    theta[:, 0, 2] = (r00 * cx + r01 * cy + t0 - cx) / half_x
    theta[:, 1, 0] = r10 * half_x / half_y
    theta[:, 1, 1] = r11
    theta[:, 1, 2] = (r10 * cx + r11 * cy + t1 - cy) / half_y
    return theta


def warp(features: torch.Tensor, theta, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp ``(B, C, H, W)`` sender maps by ``(B, 2, 3)`` matrices from :func:`bev_affine`: bilinear
    sampling with zeros outside, as ``grid_sample(align_corners=False)`` does, but with sampling positions
    computed in float64 and snapped to a cell centre when within 1e-6 of a cell, so that whole-cell moves
    copy values exactly.

    Returns the maps in the receiver grid and a ``(B, H, W)`` validity mask: the receiver cell falls inside
    the sender's grid and, if the sender's own ``mask`` ``(B, H, W)`` is given (a sparse map), on a cell the
    sender sent.
    """
    b, c, h, w = _check(features, mask)
    taps, inside = _taps(features, theta, mask)
    flat = features.reshape(b, c, h * w)
    warped = features.new_zeros(b, c, h * w)
    for index, weight in taps:
        warped += weight[:, None, :] * flat.gather(2, index[:, None, :].expand(b, c, -1))
    return warped.view(b, c, h, w), inside.view(b, h, w)


def warp_cells(features: torch.Tensor, theta, mask: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`warp` at the valid cells only (what fusion reads): ``(maps, cells, values, valid)`` with
    ``maps`` and ``cells`` (K,) the map and flattened receiver cell of each valid cell, ``values`` (K, C) the
    warped features there (the same numbers :func:`warp` gives, the sparse map's unsent cells adding nothing)
    and ``valid`` the ``(B, H, W)`` mask. A sparse map's few cells cost a few gathers, not a warp of the map."""
    b, c, h, w = _check(features, mask)
    taps, inside = _taps(features, theta, mask, sent_only=True)
    maps, cells = inside.nonzero(as_tuple=True)
    flat = features.reshape(b, c, h * w)
    values = None
    for index, weight in taps:
        index, weight = index[maps, cells], weight[maps, cells]
        if not bool((weight > 0).any()):
            continue  # a tap no valid cell reads (whole-cell moves): adding its zeros would change nothing
        term = weight[:, None] * flat[maps, :, index]
        values = term if values is None else values + term
    if values is None:
        values = features.new_zeros(len(maps), c)
    return maps, cells, values, inside.view(b, h, w)


def _check(features: torch.Tensor, mask: torch.Tensor | None) -> tuple[int, int, int, int]:
    if features.ndim != 4:
        raise ValueError(f"features must have shape (B, C, H, W), got {tuple(features.shape)}")
    b, c, h, w = features.shape
    if mask is not None and mask.shape != (b, h, w):
        raise ValueError(f"mask must have shape ({b}, {h}, {w}), got {tuple(mask.shape)}")
    return b, c, h, w


def _taps(features: torch.Tensor, theta, mask: torch.Tensor | None, sent_only: bool = False
          ) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor]:
    """The bilinear taps of every receiver cell, ``[(index (B, H W), weight (B, H W))]`` in the order their
    terms add up (a tap outside the sender's grid weighs 0), and ``inside`` (B, H W): the cell is valid. With
    ``sent_only``, a tap on a cell the sender's ``mask`` did not send weighs 0 too (its value would be zero)."""
    b, c, h, w = features.shape
    theta64 = torch.as_tensor(theta, dtype=torch.float64, device=features.device)
    if theta64.shape != (b, 2, 3):
        raise ValueError(f"theta must have shape ({b}, 2, 3), got {tuple(theta64.shape)}")
    # Receiver cell centres in normalised coordinates, mapped into the sender's, then to sender pixels.
    u = (2 * torch.arange(w, dtype=torch.float64, device=features.device) + 1) / w - 1
    v = (2 * torch.arange(h, dtype=torch.float64, device=features.device) + 1) / h - 1
    uu, vv = u[None, :].expand(h, w).reshape(-1), v[:, None].expand(h, w).reshape(-1)
    us = theta64[:, 0, 0, None] * uu + theta64[:, 0, 1, None] * vv + theta64[:, 0, 2, None]
    vs = theta64[:, 1, 0, None] * uu + theta64[:, 1, 1, None] * vv + theta64[:, 1, 2, None]
    inside = (us.abs() <= 1 + 1e-9) & (vs.abs() <= 1 + 1e-9)
    px, py = ((us + 1) * w - 1) / 2, ((vs + 1) * h - 1) / 2
    px = torch.where((px - px.round()).abs() < 1e-6, px.round(), px)
    py = torch.where((py - py.round()).abs() < 1e-6, py.round(), py)
    x0, y0 = px.floor(), py.floor()
    fx, fy = (px - x0).to(features.dtype), (py - y0).to(features.dtype)
    x0, y0 = x0.long(), y0.long()

    sent = None if mask is None else mask.reshape(b, h * w).to(features.dtype)
    covered = None if sent is None else features.new_zeros(b, h * w)
    taps = []
    for dx, dy, weight in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy),
                           (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h) & (weight > 0)
        index = yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)
        weight = weight * ok
        if sent is not None:
            on_sent = sent.gather(1, index)
            covered += weight * on_sent
            if sent_only:
                weight = weight * on_sent
        taps.append((index, weight))
    if covered is not None:
        inside &= covered > 0.5
    return taps, inside
