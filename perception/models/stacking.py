"""The fusion stack of a batch of requests: each receiver's own map in slot 0, the maps of the partners it
asked for (``"full"``, or ``"sparse"``: only the cells picked Where2comm-style, the partner's own confidence
times the receiver's request map) warped into its grid in the next slots, padded slots zero with an all-False
mask. :func:`plan_slots` lays the batch out once (warps, sparse cell masks, priors); :func:`fusion_stack`
fills the stack for one map resolution (once per backbone stage for stage-fusing models); :func:`pooled_maps`
gives what the pooling models read of it, the max and the mean over each stack, without building it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from perception.models.config import DetectorConfig
from perception.models.orientation import maps_relative
from perception.models.structures import Encoding, Request
from perception.models.warp import bev_affine, warp, warp_cells

__all__ = ["FusionSlots", "plan_slots", "fusion_stack", "pooled_maps", "request_maps", "sparse_mask", "resize_mask"]


@dataclass
class FusionSlots:
    """A batch of requests laid out for fusion: slot 0 of row b is request b's receiver, then the partners whose
    maps it asked for. Per sender (a partner in a slot): its ``rows`` (batch row), ``cols`` (slot) and
    ``senders`` (vehicle index), and ``theta`` its warps into the receivers' grids; ``cells``: (sender position,
    (H, W) cell mask) of the sparse messages; ``priors`` (B, depth, 3) or None."""

    receivers: list[int]
    depth: int
    rows: list[int]
    cols: list[int]
    senders: list[int]
    theta: np.ndarray | None = None
    cells: list[tuple[int, torch.Tensor]] = field(default_factory=list)
    priors: torch.Tensor | None = None


def plan_slots(config: DetectorConfig, encoding: Encoding, requests: Sequence[Request], speeds=None,
               device: torch.device | str | None = None) -> FusionSlots:
    """Where each request's vehicles go in the fusion stack, with the warps and sparse masks they need;
    ``speeds`` (n,) m/s become the priors' first column (on ``device``)."""
    slots = [[(r.receiver, None)] + [(p, k) for p, k in r.partners.items() if k in ("full", "sparse")]
             for r in requests]
    senders = [(b, k, sender, kind) for b, s in enumerate(slots) for k, (sender, kind) in enumerate(s) if k]
    plan = FusionSlots([r.receiver for r in requests], max(len(s) for s in slots), [b for b, _, _, _ in senders],
                       [k for _, k, _, _ in senders], [s for _, _, s, _ in senders])
    if senders:
        x_min, y_min, _, x_max, y_max, _ = config.point_range
        transforms = maps_relative(encoding.poses, encoding.map_frames, [requests[b].receiver for b, *_ in senders],
                                   [sender for _, _, sender, _ in senders])
        plan.theta = bev_affine(transforms, (x_min, y_min, x_max, y_max))
    sparse = [(i, requests[b].receiver, sender, requests[b].fraction(sender))
              for i, (b, _, sender, kind) in enumerate(senders) if kind == "sparse"]
    if sparse:
        if encoding.confidence is None:
            raise ValueError("sparse requests need an encoding made with with_ego=True (the partners' confidence)")
        requested = request_maps(encoding.confidence[[r for _, r, _, _ in sparse]],
                                 maps_relative(encoding.poses, encoding.map_frames, [k for *_, k, _ in sparse],
                                               [r for _, r, _, _ in sparse]),
                                 config)
        plan.cells = [(i, sparse_mask(encoding.confidence[k], fraction, request))
                      for (i, _, k, fraction), request in zip(sparse, requested, strict=True)]
    if speeds is not None:
        plan.priors = torch.zeros(len(requests), plan.depth, 3, device=device)
        for b, s in enumerate(slots):
            plan.priors[b, :len(s), 0] = torch.as_tensor([float(speeds[v]) for v, _ in s])
    return plan


def fusion_stack(plan: FusionSlots, own: torch.Tensor, received: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The stack (B, depth, C, H, W) and its mask (B, depth, H, W) from every vehicle's ``own`` map (n, C, H, W)
    and the map a receiver gets of it, ``received``: each receiver's own map in slot 0, its partners' received
    maps (sparse ones masked) warped into its grid; padded slots zero and False."""
    b, (c, h, w) = len(plan.receivers), own.shape[1:]
    stack = own.new_zeros(b, plan.depth, c, h, w)
    mask = torch.zeros(b, plan.depth, h, w, dtype=torch.bool, device=own.device)
    stack[:, 0] = own[torch.tensor(plan.receivers, device=own.device)]
    mask[:, 0] = True
    if plan.senders:
        senders, cells, values, valid = _sent_cells(plan, received)
        rows = torch.tensor(plan.rows, device=own.device)
        cols = torch.tensor(plan.cols, device=own.device)
        stack.view(b, plan.depth, c, h * w)[rows[senders], cols[senders], :, cells] = values
        mask[rows, cols] = valid
    return stack, mask


def _sent_cells(plan: FusionSlots, received: torch.Tensor):
    """:func:`perception.models.warp.warp_cells` of every sender's received map into its receiver's grid (a sparse
    message's unsent cells masked): (sender position, receiver cell, (K, C) values, (senders, H, W) valid)."""
    h, w = received.shape[2:]
    maps = received[torch.tensor(plan.senders, device=received.device)]
    sent_mask = None
    if plan.cells:
        sent_mask = torch.ones(len(plan.senders), h, w, dtype=torch.bool, device=received.device)
        for i, cell_mask in plan.cells:
            sent_mask[i] = resize_mask(cell_mask, (h, w))
    return warp_cells(maps, plan.theta, sent_mask)


def pooled_maps(plan: FusionSlots, own: torch.Tensor, received: torch.Tensor) -> torch.Tensor:
    """(B, 2, C, H, W): the max (``[:, 0]``) and the mean (``[:, 1]``) over each receiver's stack
    (:func:`fusion_stack`, then :func:`perception.models.fusion.pooling.masked_max` and ``masked_mean``: the same
    numbers, bit for bit), from the receivers' maps and the cells their partners sent alone: the receivers' maps
    copied twice, each sent cell folded in (in slot order), instead of a (B, depth, C, H, W) stack and three
    passes over it. In (B, C, H, W, 2) memory, the layout S-AdaFusion's convolution reads."""
    b, (c, h, w) = len(plan.receivers), own.shape[1:]
    ego = own[torch.tensor(plan.receivers, device=own.device)].reshape(b, c, h * w)
    pooled = torch.stack([ego, ego], dim=-1)  # (B, C, H W, 2)
    if plan.senders:
        senders, cells, values, _ = _sent_cells(plan, received)
        receiver = torch.tensor(plan.rows, device=own.device)[senders]
        # Flat index of (receiver, channel, cell, 0) for every sent value (K, C); + 1 is its mean slot.
        index = ((receiver[:, None] * c + torch.arange(c, device=own.device)) * (h * w) + cells[:, None]) * 2
        flat = pooled.view(-1)
        flat.scatter_reduce_(0, index.flatten(), values.flatten(), "amax")
        flat.index_add_(0, index.flatten() + 1, values.flatten())
        count = torch.ones(b * h * w, dtype=own.dtype, device=own.device)
        count.index_add_(0, receiver * (h * w) + cells, torch.ones_like(cells, dtype=own.dtype))
        pooled[..., 1] /= count.view(b, 1, h * w)
    return pooled.view(b, c, h, w, 2).permute(0, 4, 1, 2, 3)


def request_maps(receiver_confidence: torch.Tensor, sender_from_receiver: np.ndarray,
                 config: DetectorConfig) -> torch.Tensor:
    """(N, H, W) receivers' request maps, each in its sender's grid: 1 - the receiver's own confidence
    ``(N, H, W)`` where its grid covers the sender's cell, 0 elsewhere (Where2comm's request: what the receiver
    does not see well), for ``(N, 4, 4)`` ``sender_from_receiver`` transforms; one warp for all."""
    x_min, y_min, _, x_max, y_max, _ = config.point_range
    theta = bev_affine(sender_from_receiver, (x_min, y_min, x_max, y_max))
    moved, valid = warp((1.0 - receiver_confidence.float())[:, None], theta)
    return moved[:, 0] * valid.to(moved.dtype)


def sparse_mask(confidence: torch.Tensor, fraction: float, request: torch.Tensor | None = None) -> torch.Tensor:
    """(H, W) mask of the ``fraction`` of cells that score highest on the sender's own confidence (times the
    receiver's ``request`` map, when given)."""
    flat = confidence.float().flatten() if request is None else (confidence.float() * request).flatten()
    k = max(1, int(round(fraction * flat.numel())))
    mask = torch.zeros_like(flat, dtype=torch.bool)
    mask[torch.topk(flat, k).indices] = True
    return mask.view_as(confidence)


def resize_mask(mask: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """A cell mask at another resolution: a coarser cell is sent if any of its finer cells is."""
    if tuple(mask.shape) == tuple(size):
        return mask
    return F.adaptive_max_pool2d(mask[None, None].float(), size)[0, 0] > 0
