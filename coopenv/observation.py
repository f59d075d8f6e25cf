"""What each agent sees before it requests: its own state and detections, and per partner slot (nearest
first) the partner's handshake -- computed once per frame in a :class:`FrameView` shared by all agents.

Flat observation (``EGO`` then ``SLOT`` x K, float32):

    own:  speed / 30 m/s, log(1 + points) / log(1 + 1e5), boxes / 50, mean score, max score,
          handshake bytes / budget, the agent's own queue on the shared medium (bytes waiting to be sent / one
          frame of the link), the load it saw last frame (the medium's bytes on the air in its group / one frame;
          per receiver: the bytes it was sent / its budget)
    slot: valid, dx / R, dy / R, cos dyaw, sin dyaw, distance / R (R: communication range),
          log(1 + partner points) / log(1 + 1e5), partner boxes / 50, partner mean score, novelty (its boxes in
          the receiver's range that the receiver has not detected, / 10), the age of the last data received
          from the partner and of the last map (frames / 10, 1 if never or 10 frames ago or more), how long the
          receiver has had the partner in range (frames / 10, at most 1), whether a message of the partner's
          for the receiver waits in the partner's queue (1) or not (0), the link's delay this frame as the partner's
          handshake measured it (its latency under the channel conditions, in frames, clipped at 2; 0 without
          latency: a request's data take this plus their own airtime, so it tells whether a map would arrive one
          frame old or two), then the cost of each request level 1 ..
          ``MAX_LEVELS - 1`` (boxes, the sparse sizes, full) over the budget left after the handshakes
          (clipped at 10), -1 for the levels this environment does not have (so every configuration of
          ``levels=`` has the same layout, and a policy reads which levels exist from the observation). On the
          shared medium the budget is the receiver's share of the frame's airtime: what the handshakes of its group
          leave, over the group's vehicles (a request sized to it leaves room for everyone's).

The ages, the time in range, the queues and the load change with the agents' requests: the environment keeps
them per agent (:class:`Heard`, per partner id, whatever slot it is in) and :func:`observe` fills them in.

A ``Dict`` observation adds ``bev``: a (3, S, S) raster of the receiver's range with its own detections
(scores), its partners' handshake box centres, and the partners' positions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from gymnasium import spaces

from coopenv.comm import FRAME_RATE, MAX_LEVELS, MessageLevels, PayloadSizes
from coopenv.medium import domains
from perception.datasets.scene import Frame
from perception.models.head import Detections
from perception.utils.geometry import invert_pose

__all__ = ["EGO", "SLOT", "COSTS", "AGE_CAP", "FrameView", "Heard", "build_view", "observe", "bev_raster",
           "flat_space", "bev_space", "slot_features", "set_link_delays"]

EGO = ("speed", "points", "boxes", "mean_score", "max_score", "handshake", "backlog", "load")
SLOT = ("valid", "dx", "dy", "cos_dyaw", "sin_dyaw", "distance", "points", "boxes", "mean_score", "novelty",
        "age", "map_age", "tracked", "waiting", "latency", *(f"cost_{level}" for level in range(1, MAX_LEVELS)))
COSTS = slice(SLOT.index("cost_1"), len(SLOT))  # the per-level costs of a slot, level 1 first
AGE_CAP = 10
_POINTS_SCALE = np.log1p(1e5)
_COST_CAP = 10.0
_NEW_BOX_RADIUS = 2.0
_AGE_COLUMN = len(EGO) + SLOT.index("age")
_MAP_AGE_COLUMN = len(EGO) + SLOT.index("map_age")
_TRACKED_COLUMN = len(EGO) + SLOT.index("tracked")
_WAITING_COLUMN = len(EGO) + SLOT.index("waiting")
_BACKLOG_COLUMN, _LOAD_COLUMN = EGO.index("backlog"), EGO.index("load")
_LATENCY_COLUMN = len(EGO) + SLOT.index("latency")
_FRAME_MS = 1000.0 / FRAME_RATE  # the latency feature's unit: one frame
_LATENCY_CAP = 2.0


def flat_space(partners: int) -> spaces.Box:
    """The flat observation space for ``partners`` slots, with each feature's bounds."""
    own_low, own_high = [0, 0, 0, 0, 0, 0, 0, 0], [2, 1, 1, 1, 1, _COST_CAP, 1, 1]
    slot_low = [0, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0] + [-1] * (MAX_LEVELS - 1)
    slot_high = [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, _LATENCY_CAP] + [_COST_CAP] * (MAX_LEVELS - 1)
    low = np.array(own_low + slot_low * partners, dtype=np.float32)
    high = np.array(own_high + slot_high * partners, dtype=np.float32)
    return spaces.Box(low, high, dtype=np.float32)


def bev_space(size: int) -> spaces.Box:
    return spaces.Box(0.0, 1.0, (3, size, size), dtype=np.float32)


@dataclass
class FrameView:
    """One frame as the environment uses it: the backend's per-frame state, every vehicle's own detections,
    ground truth and ego-only quality, the payload costs, handshakes, partner slots and the static part of
    every agent's observation. Agents are indexed in the frame's CAV order."""

    frame: Frame
    ids: list[str]
    state: object
    ego_detections: list[Detections]
    ground_truth: list[tuple[np.ndarray, np.ndarray]]
    ego_quality: np.ndarray  # (n,) each vehicle's quality with its own detections alone
    costs: np.ndarray  # (n, levels) bytes per level of each vehicle as a sender
    handshake_in: np.ndarray  # (n,) handshake bytes each takes in from its partners in range
    slots: np.ndarray  # (n, K) partner index per slot, -1 where empty
    static: np.ndarray  # (n, len(EGO) + K len(SLOT)) observation without the ages
    relative: np.ndarray  # (n, n, 4, 4) receiver_from_sender
    index: dict[str, int] = field(init=False)  # each CAV id's index (built once, read every stage)
    valid: np.ndarray = field(init=False)  # (n, K) which slots hold a partner
    group: np.ndarray = field(init=False)  # (n,) the shared medium each vehicle is on (coopenv.medium.domains)
    # The channel's record of the frame (coopenv.channel.FrameLinks: its draws, reported poses, each link's outcome),
    # made on first use and kept with the view.
    links: object | None = field(init=False, repr=False)
    # Each vehicle's own box velocities (K, 2) from its tracks (coopenv.tracks; None: boxes are sent without).
    velocities: list[np.ndarray] | None = field(init=False, repr=False)

    def __post_init__(self):
        self.index = {cav_id: k for k, cav_id in enumerate(self.ids)}
        self.valid = self.slots >= 0
        self.group = domains(self.slots)
        self.links = None
        self.velocities = None


def build_view(frame: Frame, state: object, ego_detections: list[Detections], ground_truth: list,
               ego_quality: np.ndarray, payload: PayloadSizes, levels: MessageLevels, budget: int, partners: int,
               communication_range: float, extent: tuple[float, float, float, float],
               boxes_with_maps: bool = False, shared: bool = False) -> FrameView:
    """Everything about a frame that does not depend on the agents' actions (``boxes_with_maps``: maps carry the
    sender's boxes and their velocities too, :meth:`MessageLevels.cost`; ``shared``: ``budget`` is one medium's
    frame, each receiver's share of it what its group's handshakes leave over the group's vehicles)."""
    ids = list(frame.cavs)
    n = len(ids)
    poses = np.stack([frame.cavs[i].pose for i in ids]).reshape(n, 4, 4)
    relative = invert_pose(poses)[:, None] @ poses[None, :]
    offset = relative[:, :, :2, 3]  # (n, n, 2) sender position in the receiver's frame
    distance = np.linalg.norm(offset, axis=-1)
    n_boxes = np.array([len(d) for d in ego_detections])
    costs = levels.cost(payload, n_boxes, boxes_with_maps)
    in_range = (distance <= communication_range) & ~np.eye(n, dtype=bool)
    handshake_in = (in_range * payload.handshake(n_boxes)[None, :]).sum(axis=1)

    slots = np.full((n, partners), -1, dtype=np.int64)
    for i in range(n):
        near = np.flatnonzero(in_range[i])
        near = near[np.argsort(distance[i, near], kind="stable")][:partners]
        slots[i, :len(near)] = near

    points = np.array([len(frame.cavs[i].points) for i in ids], dtype=float)
    speed = np.array([frame.cavs[i].speed for i in ids], dtype=float)
    mean_score = np.array([d.scores.mean() if len(d) else 0.0 for d in ego_detections])
    max_score = np.array([d.scores.max() if len(d) else 0.0 for d in ego_detections])
    room = np.maximum(budget - handshake_in, 1) if not shared else \
        _shares(domains(slots), (slots >= 0).any(axis=1) * payload.handshake(n_boxes), budget)
    own = np.stack([np.clip(speed / 30.0, 0, 2), np.log1p(points) / _POINTS_SCALE, np.clip(n_boxes / 50.0, 0, 1),
                    mean_score, max_score, np.clip(handshake_in / budget, 0, _COST_CAP), np.zeros(n), np.zeros(n)],
                   axis=1)

    static = np.zeros((n, len(EGO) + partners * len(SLOT)), dtype=np.float32)
    static[:, :len(EGO)] = own
    for i in range(n):
        for s, k in enumerate(slots[i]):
            if k < 0:
                continue
            yaw = np.arctan2(relative[i, k, 1, 0], relative[i, k, 0, 0])
            level_costs = np.full(MAX_LEVELS - 1, -1.0)
            level_costs[:levels.count - 1] = np.clip(costs[k, 1:] / room[i], 0, _COST_CAP)
            row = [1.0, *np.clip(offset[i, k] / communication_range, -1, 1), np.cos(yaw), np.sin(yaw),
                   min(distance[i, k] / communication_range, 1.0), np.log1p(points[k]) / _POINTS_SCALE,
                   min(n_boxes[k] / 50.0, 1.0), mean_score[k],
                   _novelty(ego_detections[i], ego_detections[k], relative[i, k], extent),
                   1.0, 1.0, 0.0, 0.0, 0.0, *level_costs]
            start = len(EGO) + s * len(SLOT)
            static[i, start:start + len(SLOT)] = row
    return FrameView(frame, ids, state, ego_detections, ground_truth, ego_quality, costs, handshake_in, slots, static,
                     relative)


def _shares(group: np.ndarray, handshakes: np.ndarray, frame_bytes: int) -> np.ndarray:
    """(n,) each vehicle's share of one shared medium's frame: what the ``handshakes`` on the air in its ``group``
    leave, over the group's vehicles (at least a byte)."""
    sent = np.bincount(group, weights=handshakes, minlength=len(group))
    members = np.bincount(group, minlength=len(group))
    return np.maximum((frame_bytes - sent[group]) / members[group], 1.0)


def _novelty(own: Detections, theirs: Detections, receiver_from_sender: np.ndarray,
             extent: tuple[float, float, float, float]) -> float:
    """Boxes of the partner, moved into the receiver's range, with no box of the receiver's within 2 m, / 10."""
    if len(theirs) == 0:
        return 0.0
    centres = theirs.boxes[:, :2] @ receiver_from_sender[:2, :2].T + receiver_from_sender[:2, 3]
    x0, y0, x1, y1 = extent
    inside = (centres[:, 0] >= x0) & (centres[:, 0] <= x1) & (centres[:, 1] >= y0) & (centres[:, 1] <= y1)
    centres = centres[inside]
    if len(own) and len(centres):
        gap = np.linalg.norm(centres[:, None, :] - own.boxes[None, :, :2], axis=-1).min(axis=1)
        centres = centres[gap > _NEW_BOX_RADIUS]
    return min(len(centres) / 10.0, 1.0)


def slot_features(observation) -> np.ndarray:
    """(K, len(SLOT)) per-slot features of a flat observation (or of a Dict observation's ``vector``)."""
    vector = np.asarray(observation["vector"] if isinstance(observation, dict) else observation)
    partners, extra = divmod(vector.shape[-1] - len(EGO), len(SLOT))
    if extra or partners < 1:
        raise ValueError(f"observation of length {vector.shape[-1]} is not {len(EGO)} + K x {len(SLOT)} features")
    return vector[..., len(EGO):].reshape(*vector.shape[:-1], partners, len(SLOT))


def set_link_delays(view: FrameView, delay_ms: np.ndarray) -> None:
    """Fill the view's latency features from ``delay_ms`` (n, n): the delay of each (receiver, sender) link's
    handshake this frame, which the channel conditions draw (the view itself does not know them)."""
    for i in range(len(view.ids)):
        slots = view.slots[i]
        valid = slots >= 0
        columns = _LATENCY_COLUMN + len(SLOT) * np.flatnonzero(valid)
        view.static[i, columns] = np.clip(delay_ms[i, slots[valid]] / _FRAME_MS, 0.0, _LATENCY_CAP)


@dataclass
class Heard:
    """What a receiver keeps of one partner between frames: the frames in which its last data and its last map
    arrived (None: never), and the first and the last frame of the partner's current stretch in range."""

    data: int | None = None
    map: int | None = None
    since: int | None = None
    seen: int | None = None

    def see(self, t: int) -> None:
        """The partner is in range at frame ``t`` (a stretch goes on from the frame before, else starts)."""
        if self.seen != t:
            self.since = self.since if self.seen == t - 1 else t
            self.seen = t


def observe(view: FrameView, agent: int, t: int, heard: dict[str, Heard], waiting: set[str], backlog: float,
            load: float) -> np.ndarray:
    """The agent's flat observation of frame ``t``: the view's static part with what changes with requests filled
    in: per slot the age of the partner's last data and last map (frames before ``t`` since the step they arrived
    in), its time in range and whether its queue holds a message for the agent (``waiting``: partner ids), and the
    agent's own ``backlog`` and last ``load`` (each a share of one frame)."""
    obs = view.static[agent].copy()
    obs[_BACKLOG_COLUMN], obs[_LOAD_COLUMN] = min(max(backlog, 0.0), 1.0), min(max(load, 0.0), 1.0)
    for s, k in enumerate(view.slots[agent].tolist()):
        if k < 0:
            continue
        partner = heard.get(view.ids[k], Heard())
        offset = s * len(SLOT)
        obs[_AGE_COLUMN + offset] = _age(t, partner.data)
        obs[_MAP_AGE_COLUMN + offset] = _age(t, partner.map)
        obs[_TRACKED_COLUMN + offset] = min(t - partner.since, AGE_CAP) / AGE_CAP if partner.since is not None else 0.0
        obs[_WAITING_COLUMN + offset] = float(view.ids[k] in waiting)
    return obs


def _age(t: int, arrived: int | None) -> float:
    """Frames since the step of frame ``arrived`` (0 right after it, and after an episode's last step, which
    observes its own frame again), / AGE_CAP, 1 if never or long ago."""
    return 1.0 if arrived is None else min(max(t - 1 - arrived, 0), AGE_CAP) / AGE_CAP


def bev_raster(view: FrameView, agent: int, size: int, extent: tuple[float, float, float, float]) -> np.ndarray:
    """(3, S, S): the agent's own detections (score), its partners' handshake box centres, their positions."""
    x0, y0, x1, y1 = extent
    raster = np.zeros((3, size, size), dtype=np.float32)

    def cells(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        col = np.floor((xy[:, 0] - x0) / (x1 - x0) * size).astype(int)
        row = np.floor((xy[:, 1] - y0) / (y1 - y0) * size).astype(int)
        ok = (col >= 0) & (col < size) & (row >= 0) & (row < size)
        return row[ok], col[ok], ok

    own = view.ego_detections[agent]
    row, col, ok = cells(own.boxes[:, :2])
    np.maximum.at(raster[0], (row, col), own.scores[ok].astype(np.float32))
    for k in view.slots[agent][view.slots[agent] >= 0]:
        theirs = view.ego_detections[k]
        moved = theirs.boxes[:, :2] @ view.relative[agent, k, :2, :2].T + view.relative[agent, k, :2, 3]
        row, col, _ = cells(moved)
        raster[1, row, col] = 1.0
        row, col, _ = cells(view.relative[agent, k, None, :2, 3])
        raster[2, row, col] = 1.0
    return raster

