"""What crosses the V2X link: request levels, the bytes of each payload, per-frame budgets from real link
rates, and which requests a budget serves.

Levels (:class:`MessageLevels`): 0 nothing, 1 the partner's boxes (late fusion), then sparse parts of its
feature map in ascending size, and last its whole map (after the channel compressor). A sparse message
carries the cells picked Where2comm-style: the receiver's request map (where its own confidence is low,
sent to the sender as a bitmap of 4 x 4-cell blocks) times the sender's confidence, the best ``fraction`` of
the cells. Bytes are counted from what is actually sent: a header per message, then boxes (7 float32 values,
a float32 score and a uint8 class each), or feature cells x channels x bytes per value plus, for a sparse
map, the cell indices (a list of uint32 or a bitmap of the grid, whichever is smaller) and the receiver's
request map. Every partner in range also sends a small handshake (pose, point count, box count, confidence
summary and its box centres as float16), which feeds the receiver's observation and counts against its
budget.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.utils.validation import real_number

__all__ = [
    "NOTHING", "BOXES", "MAX_LEVELS", "DEFAULT_SPARSE", "MessageLevels", "LINK_PRESETS", "FRAME_RATE",
    "MAX_BUDGET", "budget_bytes", "Link", "PayloadSizes", "Allocation", "allocate",
]

NOTHING, BOXES = 0, 1
MAX_LEVELS = 8  # nothing, boxes, at most five sparse sizes, full
# Sparse sizes (fractions of the map's cells): the smallest about as many bytes as a partner's boxes.
DEFAULT_SPARSE = (0.005, 0.02, 0.1)
FRAME_RATE = 10  # Hz: a link's budget per frame is its rate / 10
MAX_BUDGET = 10 ** 9  # bytes per frame (80 Gbit/s at 10 Hz): far above any V2X link, well within int64 sums

# Effective V2X link rates (bits/s): DSRC 802.11p at 27 Mbit/s (V2X-ViT's assumption), LTE-V2X / C-V2X
# 7.2 Mbit/s and DSRC at 3.6 Mbit/s (the rates simulators use), 3GPP's extended-sensor 25 Mbit/s.
LINK_PRESETS = {"dsrc-27": 27_000_000, "3gpp-25": 25_000_000, "cv2x-7.2": 7_200_000, "dsrc-3.6": 3_600_000}

HEADER_BYTES = 32  # sender id, timestamp, pose (6 x float32), payload kind and length
BOX_BYTES = 7 * 4 + 4 + 1 + 4  # box, score, class, velocity (two float16: coopenv.tracks)
HANDSHAKE_BYTES = 48  # header + point count, box count, mean and max score
CENTRE_BYTES = 4  # a box centre as two float16
REQUEST_BLOCK = 4  # a request map bit covers 4 x 4 cells of the feature map


def budget_bytes(budget: str | int | float) -> int:
    """Bytes per frame a receiver may take in: a link preset's rate over 10 frames per second (``dsrc-27``
    337,500; ``cv2x-7.2`` 90,000; ``dsrc-3.6`` 45,000) or a byte count from 1 to :data:`MAX_BUDGET`."""
    if isinstance(budget, str):
        if budget not in LINK_PRESETS:
            raise ValueError(f"budget must be a byte count or one of {sorted(LINK_PRESETS)}, got {budget!r}")
        return LINK_PRESETS[budget] // 8 // FRAME_RATE
    if isinstance(budget, bool) or not isinstance(budget, int | float | np.integer | np.floating) \
            or not 1 <= budget <= MAX_BUDGET:  # NaN and infinities fail the comparison
        raise ValueError(f"budget must be a byte count from 1 to {MAX_BUDGET:,} or a link preset name "
                         f"({', '.join(LINK_PRESETS)}), got {budget!r}")
    return int(budget)


@dataclass(frozen=True)
class Link:
    """A V2X link as the channel uses it: the bytes it carries per 10 Hz frame (the budget) and the rate in
    bits/s they stand for, from which a message's airtime follows."""

    frame_bytes: int
    rate: float

    @classmethod
    def of(cls, budget: str | int | float) -> Link:
        """The link of a preset name (its rate, and that over 10 frames per second in bytes) or of a byte budget
        per frame (the rate that carries it)."""
        frame_bytes = budget_bytes(budget)
        rate = LINK_PRESETS[budget] if isinstance(budget, str) else frame_bytes * 8 * FRAME_RATE
        return cls(frame_bytes, float(rate))


@dataclass(frozen=True)
class MessageLevels:
    """The request levels: 0 nothing, 1 boxes, then a sparse map of each ``sparse`` fraction of the cells
    (ascending, each in (0, 1)), then the full map."""

    sparse: tuple[float, ...] = DEFAULT_SPARSE

    def __post_init__(self):
        try:
            if isinstance(self.sparse, str | bytes):
                raise TypeError
            sparse = tuple(real_number(f, f"levels[{k}]") for k, f in enumerate(self.sparse))
        except TypeError:
            raise ValueError(f"levels must be a sequence of sparse cell fractions, got {self.sparse!r}") from None
        if not all(0 < f < 1 for f in sparse) or list(sparse) != sorted(set(sparse)):
            raise ValueError(f"levels must be distinct ascending fractions in (0, 1), got {self.sparse!r}")
        if len(sparse) > MAX_LEVELS - 3:
            raise ValueError(f"levels may hold at most {MAX_LEVELS - 3} sparse sizes, got {len(sparse)}")
        object.__setattr__(self, "sparse", sparse)

    @property
    def count(self) -> int:
        """Number of levels, nothing and full included."""
        return len(self.sparse) + 3

    @property
    def full(self) -> int:
        return len(self.sparse) + 2

    def kind(self, level: int) -> str:
        """The request kind of a level: "nothing", "boxes", "sparse" or "full"."""
        return "nothing" if level == NOTHING else "boxes" if level == BOXES else \
            "full" if level == self.full else "sparse"

    def fraction(self, level: int) -> float:
        """The cell fraction of a sparse level."""
        return self.sparse[level - 2]

    def name(self, level: int) -> str:
        """"nothing", "boxes", "sparse-0.5%", ..., "full"."""
        kind = self.kind(level)
        return f"sparse-{100 * self.fraction(level):g}%" if kind == "sparse" else kind

    @property
    def names(self) -> list[str]:
        return [self.name(level) for level in range(self.count)]

    def cost(self, payload: PayloadSizes, n_boxes, boxes_with_maps: bool = False) -> np.ndarray:
        """(..., count) bytes of each level for senders with ``n_boxes`` boxes; ``boxes_with_maps``: every map
        also carries the sender's boxes with their velocities (what moves its objects' cells to the receiver's
        time, :mod:`perception.models.motion`)."""
        n_boxes = np.asarray(n_boxes, dtype=np.int64)
        out = np.zeros(n_boxes.shape + (self.count,), dtype=np.int64)
        out[..., BOXES] = HEADER_BYTES + BOX_BYTES * n_boxes
        for level, fraction in enumerate(self.sparse, start=2):
            out[..., level] = payload.sparse_bytes(fraction)
        out[..., self.full] = HEADER_BYTES + round(payload.cells * payload.values_per_cell) * payload.bytes_per_value
        if boxes_with_maps:
            out[..., 2:] += BOX_BYTES * n_boxes[..., None]
        return out


@dataclass(frozen=True)
class PayloadSizes:
    """Sizes of a detector's feature messages: the cells of its map, the values a full message carries per
    cell (its transmitted channels; for models that send every backbone stage, their total over the cells of
    the output map) and the bytes per value (2: float16)."""

    cells: int
    values_per_cell: float
    bytes_per_value: int = 2

    def __post_init__(self):
        if self.cells < 1 or self.values_per_cell <= 0 or self.bytes_per_value < 1:
            raise ValueError(f"cells, values_per_cell and bytes_per_value must be positive, got {self}")

    def sparse_cells(self, fraction: float) -> int:
        """Cells a sparse message of ``fraction`` carries."""
        return max(1, int(round(fraction * self.cells)))

    def sparse_bytes(self, fraction: float) -> int:
        """A sparse message: header, its cells' values, their indices (uint32 list or grid bitmap, the
        smaller) and the receiver's request map (one bit per block of cells, with its own header)."""
        cells = self.sparse_cells(fraction)
        index_bytes = min(4 * cells, (self.cells + 7) // 8)
        request_map = HEADER_BYTES + (-(-self.cells // REQUEST_BLOCK ** 2) + 7) // 8
        return HEADER_BYTES + round(cells * self.values_per_cell) * self.bytes_per_value + index_bytes + request_map

    def handshake(self, n_boxes) -> np.ndarray:
        """Bytes of the handshakes of senders with ``n_boxes`` boxes each."""
        return HANDSHAKE_BYTES + CENTRE_BYTES * np.asarray(n_boxes, dtype=np.int64)


@dataclass
class Allocation:
    """Which requests a budget served: ``served`` (R,) bool per request, and per receiver the bytes taken
    in (handshakes plus served payloads) and the number of requests dropped."""

    served: np.ndarray
    bytes: np.ndarray
    dropped: np.ndarray


def allocate(receivers: np.ndarray, costs: np.ndarray, handshake: np.ndarray, budget: int) -> Allocation:
    """Serve requests cheapest first within each receiver's budget; drop the rest.

    ``receivers`` (R,) is the receiver of each request, ``costs`` (R,) its bytes, ``handshake`` (A,) the
    handshake bytes each of the A receivers takes in first; each receiver has ``budget`` bytes. Ties keep
    request order. (The shared medium's schedule is :func:`coopenv.medium.schedule`.)
    """
    receivers = np.asarray(receivers, dtype=np.int64)
    costs = np.asarray(costs, dtype=np.int64)
    handshake = np.asarray(handshake, dtype=np.int64)
    n_agents = len(handshake)
    served = np.zeros(len(costs), dtype=bool)
    # Per receiver: sort by (receiver, cost), cumulative cost within each receiver.
    order = np.lexsort((np.arange(len(costs)), costs, receivers))
    sorted_receivers, sorted_costs = receivers[order], costs[order]
    cumulative = np.cumsum(sorted_costs)
    starts = np.searchsorted(sorted_receivers, np.arange(n_agents))
    before = np.concatenate([[0], cumulative])[starts]
    within = cumulative - before[sorted_receivers]
    served[order[within <= (budget - handshake)[sorted_receivers]]] = True
    taken = handshake + np.bincount(receivers[served], weights=costs[served], minlength=n_agents).astype(np.int64)
    dropped = np.bincount(receivers[~served], minlength=n_agents)
    return Allocation(served, taken, dropped)
