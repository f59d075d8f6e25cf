"""3D boxes: corners, rotated BEV IoU (exact polygon intersection), 3D IoU, axis-aligned BEV IoU and NMS.

A box is ``(x, y, z, l, w, h, yaw)``: centre, length along the heading, width, height, heading in radians.
Every function takes numpy arrays or torch tensors (CPU or CUDA) and answers in the same kind: numpy in,
numpy out; a tensor in, a tensor out on its device.

The rotated IoU is the exact area of the convex intersection of two rectangles: its vertices are the
corners of each box inside the other and the crossings of their edges (at most 24 candidates), sorted by
angle around their centroid and summed with the shoelace formula. Only pairs whose circumscribed circles
meet are computed; all others are 0. Everything is batched, in chunks that bound memory.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from perception.utils.validation import check_finite_tensor, check_shape

__all__ = [
    "box_corners",
    "bev_corners",
    "bev_iou",
    "bev_iou_pair64",
    "iou_3d",
    "axis_aligned_bev_iou",
    "nms",
    "as_box_tensor",
]

# Pairs per batch of the exact intersection: small enough to stay in cache on a CPU.
_CHUNK_PAIRS = {"cpu": 1 << 13, "cuda": 1 << 18}
# Up to this many pairs, candidate pairs come from a dense distance matrix; beyond, from a sweep along x.
_DENSE_PAIRS = 1 << 14
# Local rectangle corners, counter-clockwise from front-left: (+l, +w), (-l, +w), (-l, -w), (+l, -w).
_CORNER_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))
_TINY64 = float(np.finfo(np.float64).tiny)  # the union's floor, as the torch path's clamp_min


def as_box_tensor(boxes, name: str = "boxes", dtype: torch.dtype | None = None) -> torch.Tensor:
    """Validate ``(N, 7)`` boxes (finite, non-negative sizes) and return a float tensor (no copy if possible).

    numpy float32 and float64 keep their dtype; other inputs become float64 (numpy) or float32 (tensors).
    """
    if isinstance(boxes, torch.Tensor):
        tensor = boxes if boxes.is_floating_point() else boxes.float()
    else:
        try:
            array = np.asarray(boxes)
            if array.dtype not in (np.float32, np.float64):
                array = array.astype(np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{name} must be a numeric array, got {type(boxes).__name__}") from error
        tensor = torch.from_numpy(np.ascontiguousarray(array))
    if tensor.ndim == 1 and tensor.numel() == 0:
        tensor = tensor.reshape(0, 7)
    check_shape(tuple(tensor.shape), name, (7,))
    if tensor.ndim != 2:
        raise ValueError(f"{name} must have shape (N, 7), got {tuple(tensor.shape)}")
    check_finite_tensor(tensor, name)
    if tensor.numel() and bool((tensor[:, 3:6] < 0).any()):
        raise ValueError(f"{name} has negative sizes (l, w, h must be >= 0)")
    return tensor if dtype is None else tensor.to(dtype)


def _common(a, b, name_a: str = "a", name_b: str = "b") -> tuple[torch.Tensor, torch.Tensor, bool]:
    """Validate two box sets; return tensors of a common dtype and device, and whether to answer in numpy."""
    as_numpy = not isinstance(a, torch.Tensor) and not isinstance(b, torch.Tensor)
    ta, tb = as_box_tensor(a, name_a), as_box_tensor(b, name_b)
    device = ta.device if isinstance(a, torch.Tensor) else tb.device
    dtype = torch.promote_types(ta.dtype, tb.dtype)
    return ta.to(device=device, dtype=dtype), tb.to(device=device, dtype=dtype), as_numpy


def _answer(tensor: torch.Tensor, as_numpy: bool):
    return tensor.cpu().numpy() if as_numpy else tensor


def _bev_corners(boxes: torch.Tensor, centre: torch.Tensor | None = None) -> torch.Tensor:
    """(N, 4, 2) counter-clockwise BEV corners around ``centre`` (default: each box's own centre)."""
    signs = torch.tensor(_CORNER_SIGNS, dtype=boxes.dtype, device=boxes.device)
    local = signs * (boxes[:, None, 3:5] / 2)
    cos, sin = torch.cos(boxes[:, 6:7]), torch.sin(boxes[:, 6:7])
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    centre = boxes[:, :2] if centre is None else centre
    return torch.stack([x, y], dim=-1) + centre[:, None, :]


def bev_corners(boxes):
    """The 4 BEV corners, ``(N, 4, 2)``, counter-clockwise from front-left (front = +l along the heading)."""
    as_numpy = not isinstance(boxes, torch.Tensor)
    return _answer(_bev_corners(as_box_tensor(boxes)), as_numpy)


def box_corners(boxes):
    """The 8 corners, ``(N, 8, 3)``: the bottom face (z - h/2) counter-clockwise from front-left, then the
    top face in the same order."""
    as_numpy = not isinstance(boxes, torch.Tensor)
    tensor = as_box_tensor(boxes)
    flat = _bev_corners(tensor)
    bottom = (tensor[:, 2] - tensor[:, 5] / 2)[:, None, None].expand(-1, 4, 1)
    top = (tensor[:, 2] + tensor[:, 5] / 2)[:, None, None].expand(-1, 4, 1)
    corners = torch.cat([torch.cat([flat, bottom], -1), torch.cat([flat, top], -1)], dim=1)
    return _answer(corners, as_numpy)


def _cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _inside(points: torch.Tensor, boxes: torch.Tensor, centres: torch.Tensor, eps: float) -> torch.Tensor:
    """Whether (K, P, 2) points lie in the (K,) boxes centred at ``centres``, boundary included."""
    d = points - centres[:, None, :]
    cos, sin = torch.cos(boxes[:, None, 6]), torch.sin(boxes[:, None, 6])
    u = d[..., 0] * cos + d[..., 1] * sin
    v = -d[..., 0] * sin + d[..., 1] * cos
    return (u.abs() <= boxes[:, None, 3] / 2 + eps) & (v.abs() <= boxes[:, None, 4] / 2 + eps)


def _intersection_area_chunk(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Exact BEV intersection areas of (K, 7) box pairs, elementwise."""
    # Tolerances: on the boundary counts as inside; edges closer to parallel than ``parallel`` radians
    # do not cross (their shared stretch is covered by the corners inside the other box).
    eps, parallel = (1e-9, 1e-12) if a.dtype == torch.float64 else (1e-5, 1e-6)
    # Work around a's centre so that large world coordinates do not cost precision.
    zero = torch.zeros_like(a[:, :2])
    offset = b[:, :2] - a[:, :2]
    ca, cb = _bev_corners(a, zero), _bev_corners(b, offset)  # (K, 4, 2)

    a_in_b = _inside(ca, b, offset, eps)
    b_in_a = _inside(cb, a, zero, eps)

    # Edge i of a (p + t r) against edge j of b (q + u s), all 16 at once: (K, 4, 4).
    p, r = ca[:, :, None, :], (ca.roll(-1, dims=1) - ca)[:, :, None, :]
    q, s = cb[:, None, :, :], (cb.roll(-1, dims=1) - cb)[:, None, :, :]
    denom = _cross(r, s)
    scale = torch.linalg.vector_norm(r, dim=-1) * torch.linalg.vector_norm(s, dim=-1)
    crossing = denom.abs() > parallel * scale
    safe = torch.where(crossing, denom, torch.ones_like(denom))
    qp = q - p
    t = _cross(qp, s) / safe
    u = _cross(qp, r) / safe
    crossing &= (t >= -eps) & (t <= 1 + eps) & (u >= -eps) & (u <= 1 + eps)
    hits = (p + t[..., None] * r).reshape(-1, 16, 2)

    points = torch.cat([ca, cb, hits], dim=1)  # (K, 24, 2)
    valid = torch.cat([a_in_b, b_in_a, crossing.reshape(-1, 16)], dim=1)
    count = valid.sum(dim=1)
    weights = valid.to(points.dtype)
    centroid = (points * weights[..., None]).sum(1) / count.clamp_min(1)[:, None].to(points.dtype)
    # Invalid candidates move to the centroid (where they add nothing to the shoelace sum) and sort last.
    rel = (points - centroid[:, None, :]) * weights[..., None]
    angle = torch.atan2(rel[..., 1], rel[..., 0]).masked_fill_(~valid, 10.0)
    order = angle.argsort(dim=1)
    rel = rel.gather(1, order[..., None].expand(-1, -1, 2))
    # Shoelace over the sorted valid vertices: consecutive terms, then the closing edge last -> first.
    twice_area = _cross(rel[:, :-1], rel[:, 1:]).sum(dim=1)
    last = rel.gather(1, (count - 1).clamp_min(0)[:, None, None].expand(-1, 1, 2))[:, 0]
    twice_area = twice_area + _cross(last, rel[:, 0])
    return torch.where(count >= 3, 0.5 * twice_area.abs(), torch.zeros_like(twice_area))


def _intersection_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Exact BEV intersection areas of (K, 7) pairs, elementwise; pairs whose circumscribed circles do not
    meet are 0 without computing. On the CPU a compiled polygon clipper does the work; elsewhere batched
    torch (the candidate-vertex method)."""
    area = torch.zeros(a.shape[0], dtype=a.dtype, device=a.device)
    reach = (torch.hypot(a[:, 3], a[:, 4]) + torch.hypot(b[:, 3], b[:, 4])) / 2
    near = torch.nonzero(torch.hypot(*(a[:, :2] - b[:, :2]).unbind(-1)) <= reach * (1 + 1e-6)).flatten()
    if a.device.type == "cpu":
        pairs_a = a[near].detach().to(torch.float64).numpy()
        pairs_b = b[near].detach().to(torch.float64).numpy()
        area[near] = torch.from_numpy(_clipped_areas(pairs_a, pairs_b)).to(a.dtype)
        return area
    chunk = _CHUNK_PAIRS.get(a.device.type, _CHUNK_PAIRS["cuda"])
    for start in range(0, near.numel(), chunk):
        index = near[start:start + chunk]
        area[index] = _intersection_area_chunk(a[index], b[index])
    return area


@numba.njit(cache=True, nogil=True)
def _rectangle(box, cx, cy, corners):  # pragma: no cover - compiled
    """Write the 4 counter-clockwise BEV corners of a box, relative to (cx, cy), into ``corners`` (4, 2)."""
    c, s = np.cos(box[6]), np.sin(box[6])
    hl, hw = box[3] / 2, box[4] / 2
    x, y = box[0] - cx, box[1] - cy
    for k in range(4):
        dx = hl if k == 0 or k == 3 else -hl
        dy = hw if k < 2 else -hw
        corners[k, 0] = x + c * dx - s * dy
        corners[k, 1] = y + s * dx + c * dy


@numba.njit(cache=True, nogil=True)
def _pair_area(a, b, polygon, clipped, pb):  # pragma: no cover - compiled
    """Intersection area of two float64 boxes (7,): box a clipped by each edge of box b (Sutherland-Hodgman;
    both convex and counter-clockwise), then the shoelace area. ``polygon``, ``clipped`` (16, 2) and ``pb``
    (4, 2) are scratch arrays."""
    cx, cy = a[0], a[1]  # work around a's centre: large coordinates cost no precision
    _rectangle(a, cx, cy, polygon)
    _rectangle(b, cx, cy, pb)
    n = 4
    scale = max(a[3], a[4], b[3], b[4], 1e-12)
    eps = 1e-12 * scale * scale
    for e in range(4):
        x1, y1 = pb[e, 0], pb[e, 1]
        x2, y2 = pb[(e + 1) % 4, 0], pb[(e + 1) % 4, 1]
        m = 0
        for v in range(n):
            u = (v + n - 1) % n  # the previous vertex
            px, py = polygon[u, 0], polygon[u, 1]
            qx, qy = polygon[v, 0], polygon[v, 1]
            side_p = (x2 - x1) * (py - y1) - (y2 - y1) * (px - x1)
            side_q = (x2 - x1) * (qy - y1) - (y2 - y1) * (qx - x1)
            if side_q >= -eps:
                if side_p < -eps:
                    t = side_p / (side_p - side_q)
                    clipped[m, 0], clipped[m, 1] = px + t * (qx - px), py + t * (qy - py)
                    m += 1
                clipped[m, 0], clipped[m, 1] = qx, qy
                m += 1
            elif side_p >= -eps:
                t = side_p / (side_p - side_q)
                clipped[m, 0], clipped[m, 1] = px + t * (qx - px), py + t * (qy - py)
                m += 1
        n = m
        polygon[:n] = clipped[:n]
        if n == 0:
            return 0.0
    twice = 0.0
    for v in range(n):
        u = (v + n - 1) % n
        twice += polygon[u, 0] * polygon[v, 1] - polygon[v, 0] * polygon[u, 1]
    return 0.5 * abs(twice) if n >= 3 else 0.0


@numba.njit(cache=True, nogil=True)
def _clipped_areas(a, b):  # pragma: no cover - compiled
    """Intersection areas of (K, 7) float64 box pairs, elementwise."""
    out = np.zeros(a.shape[0])
    polygon = np.empty((16, 2))
    clipped = np.empty((16, 2))
    corners = np.empty((4, 2))
    for k in range(a.shape[0]):
        out[k] = _pair_area(a[k], b[k], polygon, clipped, corners)
    return out


@numba.njit(cache=True, nogil=True)
def bev_iou_pair64(a, b, polygon, clipped, corners):  # pragma: no cover - compiled
    """Compiled BEV IoU of two float64 boxes (7,), for other compiled loops: :func:`_bev_iou_pairs`'s number
    (boxes whose circumscribed circles do not meet are 0 without clipping). ``polygon``, ``clipped`` (16, 2) and
    ``corners`` (4, 2) are scratch arrays."""
    reach = (np.hypot(a[3], a[4]) + np.hypot(b[3], b[4])) / 2
    if np.hypot(a[0] - b[0], a[1] - b[1]) > reach * (1 + 1e-6):
        return 0.0
    inter = _pair_area(a, b, polygon, clipped, corners)
    union = a[3] * a[4] + b[3] * b[4] - inter
    return min(max(inter / max(union, _TINY64), 0.0), 1.0) if union > 0 else 0.0


@numba.njit(cache=True, nogil=True)
def _greedy_nms(boxes, labels, starts, neighbours, threshold):  # pragma: no cover - compiled
    """Greedy NMS over score-sorted float64 boxes; ``neighbours[starts[i]:starts[i + 1]]`` are the later
    boxes whose circles meet box i's. IoU is computed only for the pairs a kept box needs. Returns the
    keep mask."""
    n = boxes.shape[0]
    suppressed = np.zeros(n, np.bool_)
    keep = np.zeros(n, np.bool_)
    polygon = np.empty((16, 2))
    clipped = np.empty((16, 2))
    corners = np.empty((4, 2))
    for i in range(n):
        if suppressed[i]:
            continue
        keep[i] = True
        area_i = boxes[i, 3] * boxes[i, 4]
        for p in range(starts[i], starts[i + 1]):
            j = neighbours[p]
            if suppressed[j] or labels[j] != labels[i]:
                continue
            inter = _pair_area(boxes[i], boxes[j], polygon, clipped, corners)
            union = area_i + boxes[j, 3] * boxes[j, 4] - inter
            if union > 0 and inter / union > threshold:
                suppressed[j] = True
    return keep


def _pair_indices(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices (i, j) of the pairs whose circumscribed circles meet: the only ones that can overlap.

    A sweep along x (b sorted by x, a window per box of a) keeps the candidates near-linear in number for
    boxes spread over a scene, instead of testing all N x M pairs."""
    reach_a = torch.hypot(a[:, 3], a[:, 4]) / 2
    reach_b = torch.hypot(b[:, 3], b[:, 4]) / 2
    if a.shape[0] * b.shape[0] <= _DENSE_PAIRS:
        near = torch.cdist(a[:, :2], b[:, :2]) <= (reach_a[:, None] + reach_b[None, :]) * (1 + 1e-6)
        return torch.nonzero(near, as_tuple=True)
    x_sorted, by_x = torch.sort(b[:, 0])
    window = (reach_a + reach_b.max()) * (1 + 1e-6)
    low = torch.searchsorted(x_sorted, a[:, 0] - window)
    high = torch.searchsorted(x_sorted, a[:, 0] + window, right=True)
    counts = high - low
    i = torch.repeat_interleave(torch.arange(a.shape[0], device=a.device), counts)
    first = torch.repeat_interleave(counts.cumsum(0) - counts, counts)
    step = torch.arange(i.numel(), device=a.device) - first
    j = by_x[low[i] + step]
    distance = torch.hypot(a[i, 0] - b[j, 0], a[i, 1] - b[j, 1])
    near = distance <= (reach_a[i] + reach_b[j]) * (1 + 1e-6)
    return i[near], j[near]


def _pairwise(a: torch.Tensor, b: torch.Tensor, elementwise: bool, measure) -> torch.Tensor:
    if elementwise:
        if a.shape[0] != b.shape[0]:
            raise ValueError(f"elementwise IoU needs a and b of the same length, got {a.shape[0]} and "
                             f"{b.shape[0]}")
        return measure(a, b)
    out = torch.zeros(a.shape[0], b.shape[0], dtype=a.dtype, device=a.device)
    if a.shape[0] and b.shape[0]:
        i, j = _pair_indices(a, b)
        out[i, j] = measure(a[i], b[j])
    return out


def _bev_iou_pairs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    inter = _intersection_area(a, b)
    union = a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter
    return torch.where(union > 0, inter / union.clamp_min(torch.finfo(a.dtype).tiny), 0.0).clamp(0.0, 1.0)


def _iou_3d_pairs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    bottom = torch.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    top = torch.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    inter = _intersection_area(a, b) * (top - bottom).clamp_min(0)
    union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    return torch.where(union > 0, inter / union.clamp_min(torch.finfo(a.dtype).tiny), 0.0).clamp(0.0, 1.0)


def bev_iou(a, b, elementwise: bool = False):
    """Rotated bird's-eye-view IoU: ``(N, M)`` for every pair, or ``(N,)`` for aligned pairs when
    ``elementwise``. Exact polygon intersection; 0 where the union is empty."""
    ta, tb, as_numpy = _common(a, b)
    return _answer(_pairwise(ta, tb, elementwise, _bev_iou_pairs), as_numpy)


def iou_3d(a, b, elementwise: bool = False):
    """3D IoU of yaw-rotated boxes: BEV intersection times z overlap over the union of volumes."""
    ta, tb, as_numpy = _common(a, b)
    return _answer(_pairwise(ta, tb, elementwise, _iou_3d_pairs), as_numpy)


def axis_aligned_bev_iou(a, b):
    """``(N, M)`` IoU of the axis-aligned BEV rectangles enclosing the rotated boxes (their "standup"
    boxes), the cheap measure anchor assignment uses; in metres, without OpenCOOD's +1 pixel convention."""
    ta, tb, as_numpy = _common(a, b)

    def envelope(boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cos, sin = torch.cos(boxes[:, 6]).abs(), torch.sin(boxes[:, 6]).abs()
        half = torch.stack([cos * boxes[:, 3] + sin * boxes[:, 4],
                            sin * boxes[:, 3] + cos * boxes[:, 4]], dim=-1) / 2
        return boxes[:, :2] - half, boxes[:, :2] + half

    low_a, high_a = envelope(ta)
    low_b, high_b = envelope(tb)
    size = (torch.minimum(high_a[:, None], high_b[None]) - torch.maximum(low_a[:, None], low_b[None]))
    inter = size.clamp_min(0).prod(dim=-1)
    area_a, area_b = (high_a - low_a).prod(-1), (high_b - low_b).prod(-1)
    union = area_a[:, None] + area_b[None, :] - inter
    iou = torch.where(union > 0, inter / union.clamp_min(torch.finfo(ta.dtype).tiny), 0.0)
    return _answer(iou, as_numpy)


def nms(boxes, scores, iou_threshold: float, labels=None, top_k: int | None = None):
    """Greedy rotated NMS on BEV IoU. Returns indices of the kept boxes, highest score first.

    A box is suppressed by a kept box of higher score whose IoU with it is above ``iou_threshold``. With
    ``labels``, boxes of different classes never suppress each other. With ``top_k``, only the ``top_k``
    highest-scoring boxes enter NMS. Ties in score keep the input order.
    """
    as_numpy = not isinstance(boxes, torch.Tensor)
    tboxes = as_box_tensor(boxes)
    device = tboxes.device
    tscores = torch.as_tensor(scores, device=device)
    if tscores.ndim != 1 or tscores.shape[0] != tboxes.shape[0]:
        raise ValueError(f"scores must have shape ({tboxes.shape[0]},), got {tuple(tscores.shape)}")
    check_finite_tensor(tscores.to(torch.float64), "scores")
    if not np.isfinite(iou_threshold):
        raise ValueError(f"iou_threshold must be finite, got {iou_threshold}")
    if top_k is not None and top_k < 0:
        raise ValueError(f"top_k must be >= 0, got {top_k}")
    tlabels = None
    if labels is not None:
        tlabels = torch.as_tensor(labels, device=device)
        if tlabels.shape != tscores.shape:
            raise ValueError(f"labels must have shape ({tboxes.shape[0]},), got {tuple(tlabels.shape)}")

    order = torch.sort(tscores, descending=True, stable=True).indices
    if top_k is not None:
        order = order[:top_k]
    if order.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return _answer(empty, as_numpy)
    sorted_boxes = tboxes[order]
    sorted_labels = tlabels[order] if tlabels is not None else torch.zeros(len(order), dtype=torch.long,
                                                                            device=device)
    kept = _nms_sorted(sorted_boxes, sorted_labels, float(iou_threshold), compiled=device.type == "cpu")
    return _answer(order[torch.from_numpy(kept).to(device)], as_numpy)


def _nms_sorted(boxes: torch.Tensor, labels: torch.Tensor, threshold: float, compiled: bool) -> np.ndarray:
    """Positions kept by greedy NMS over score-sorted boxes. ``compiled`` (the CPU): one compiled pass that
    computes IoU only for the pairs a kept box needs; otherwise every candidate pair's IoU in a batch (the
    GPU's strength), then the greedy pass."""
    i, j = _pair_indices(boxes, boxes)
    pair = (i < j) & (labels[i] == labels[j])
    i, j = i[pair], j[pair]
    if compiled:
        by_first = torch.argsort(i, stable=True)
        starts = torch.searchsorted(i[by_first], torch.arange(len(boxes) + 1))
        mask = _greedy_nms(boxes.detach().to(torch.float64).numpy(), labels.numpy().astype(np.int64),
                           starts.numpy(), j[by_first].numpy(), threshold)
        return np.flatnonzero(mask)
    overlap = _bev_iou_pairs(boxes[i], boxes[j]) > threshold
    return _greedy_keep(len(boxes), i[overlap].cpu().numpy(), j[overlap].cpu().numpy())


def _greedy_keep(n: int, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Positions kept by greedy suppression over ``n`` score-sorted boxes, given the overlapping pairs
    ``first < second``. Loops only over boxes that have overlaps, each step a vectorised slice."""
    suppressed = np.zeros(n, dtype=bool)
    order = np.argsort(first, kind="stable")
    first, second = first[order], second[order]
    starts = np.searchsorted(first, np.arange(n + 1))
    for box in np.unique(first):
        if not suppressed[box]:
            suppressed[second[starts[box]:starts[box + 1]]] = True
    return np.flatnonzero(~suppressed)
