"""The V2X channel, one stage of the step: which requests the budget serves, and what each served message meets
on its way under the channel conditions (:mod:`coopenv.conditions`): loss, latency and the sender's pose error.

:meth:`Channel.serve` takes a frame's :class:`~coopenv.observation.FrameView` and the step's :class:`Requests`
and returns :class:`Served`. Requests are served cheapest first within the receiver's byte budget (or one
budget for all links, ``shared_channel``), handshakes first (:func:`coopenv.comm.allocate`). Under non-ideal
conditions each served message may be lost; the others arrive ``latency_ms`` late and carry the sender's data
of an earlier frame (the conditions' staleness rule says which), at the pose the sender reported then. The channel
therefore keeps the episode's recent frames (:meth:`Channel.start`, :meth:`Channel.advance`); what it works
out about a frame (its draws, the senders' reported poses, each link's outcome) is kept with the frame's view.
Everything asked of the conditions goes through their methods, so a :class:`~coopenv.conditions.Conditions`
subclass changes the channel wherever it is used.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from coopenv.backends import Delivery, Previous
from coopenv.comm import Allocation, Link, MessageLevels, PayloadSizes, allocate
from coopenv.conditions import Conditions, FrameDraws
from coopenv.observation import FrameView
from perception.datasets.latency import delayed_frame
from perception.utils.geometry import relative

__all__ = ["Requests", "Served", "FrameLinks", "Channel"]


@dataclass
class Requests:
    """What the agents ask for this frame: each live agent's request level per slot (``per_slot``), and the
    requests that ask a partner in a slot for something, flattened (frame indices of receiver and sender, level,
    bytes)."""

    per_slot: dict[str, np.ndarray]
    receivers: np.ndarray
    senders: np.ndarray
    asked: np.ndarray
    costs: np.ndarray


@dataclass
class Served:
    """The channel's answer: the allocation, per receiver index ``{sender index: level}`` transmitted within
    the budget, and under non-ideal conditions what arrived (``deliveries``, None when the channel is ideal and
    every transmitted message arrives as the partner's current data), each link's latency and the lost
    messages; ``draws``: the frame's draws of the conditions."""

    allocation: Allocation
    transmitted: dict[int, dict[int, int]]
    deliveries: dict[int, dict[int, Delivery]] | None
    latency_ms: dict[int, dict[int, float]]
    lost: dict[int, list[int]]
    draws: FrameDraws

    def arrived(self, receiver: int) -> Iterable[int]:
        """The senders whose message reached ``receiver``."""
        return self.transmitted[receiver] if self.deliveries is None else self.deliveries[receiver]


@dataclass
class FrameLinks:
    """What the channel worked out about one frame, a pure function of the episode and the frame (kept with its
    view, so that revisits of a pre-rolled episode and late deliveries ask once): the conditions' draws, the
    poses the senders reported, and each link's outcome by (receiver, sender, level): None if lost, else its
    latency (ms) and the delivery."""

    draws: FrameDraws
    reported: np.ndarray | None = None
    outcomes: dict[tuple[int, int, int], tuple[float, Delivery] | None] = field(default_factory=dict)


class Channel:
    """The links between the vehicles of one environment: ``link`` (the budget and the rate it stands for),
    per receiver or ``shared`` by all, the request ``levels``, the ``conditions`` and the ``payload`` sizes;
    ``velocities_with``: the message kinds that carry the sender's box velocities (its tracks, kept with each
    frame's view), so that a receiver can move late data to its own time; ``feature_flow``: maps carry their
    change since the sender's previous frame (the previous frame's state goes with each map delivery)."""

    def __init__(self, link: Link, levels: MessageLevels, conditions: Conditions, payload: PayloadSizes,
                 shared: bool = False, velocities_with: Sequence[str] = (), feature_flow: bool = False):
        self.link = link
        self.velocities_with = frozenset(velocities_with)
        self.feature_flow = bool(feature_flow)
        self.levels = levels
        self.conditions = conditions
        self.payload = payload
        self.shared = shared
        self._seed = 0
        self._t = 0
        self._episode: Sequence[FrameView] | None = None
        self._history: deque[FrameView] = deque()  # the recent live frames, the current one last

    # ------------------------------------------------------------------------------------ the episode
    def start(self, seed: int) -> None:
        """A new episode, whose draws are seeded by ``seed``; its frames follow (:meth:`hold` or :meth:`advance`)."""
        self._seed = int(seed)
        self._t = 0
        self._episode = None
        self._history = deque(maxlen=self.conditions.history + 1 + self.feature_flow)  # + the frame before

    def hold(self, episode: Sequence[FrameView]) -> None:
        """Every frame of the episode is at hand (a pre-rolled episode): late messages read any of them."""
        self._episode = episode

    def advance(self, view: FrameView | None = None) -> None:
        """The next frame (its view, for live traffic: the channel keeps the last ``conditions.history``)."""
        if self._history or self._episode is not None:
            self._t += 1
        if view is not None:
            self._history.append(view)

    # ------------------------------------------------------------------------------------ per frame
    def frame(self, view: FrameView, t: int) -> FrameLinks:
        """The channel's record of frame ``t`` of this episode (its draws made on first use)."""
        if view.links is None:
            view.links = FrameLinks(self.conditions.draw(self._seed, t, len(view.ids)))
        return view.links

    def link_delays(self, view: FrameView, t: int) -> np.ndarray:
        """(n, n) ms: each (receiver, sender) link's delay in frame ``t``, as the sender's handshake measures it
        (every message on a link in a frame shares its jitter)."""
        jitter = self.frame(view, t).draws.jitter
        handshakes = self.payload.handshake(np.array([len(d) for d in view.ego_detections]))
        return self.conditions.latency_ms(jitter, np.broadcast_to(handshakes[None, :], jitter.shape), self.link.rate)

    def serve(self, view: FrameView, requests: Requests, receivers: Sequence[int]) -> Served:
        """Serve ``requests`` on the current frame for the live ``receivers`` (frame indices): cheapest first
        within the budget (handshakes first); then, under the conditions, lose some messages and deliver the
        others late, at the poses their senders reported."""
        allocation = allocate(requests.receivers, requests.costs, view.handshake_in, self.link.frame_bytes,
                              self.shared)
        transmitted: dict[int, dict[int, int]] = {r: {} for r in receivers}
        served = allocation.served
        for r, k, level in zip(requests.receivers[served].tolist(), requests.senders[served].tolist(),
                               requests.asked[served].tolist(), strict=True):
            transmitted[r][k] = level
        latency = {r: dict.fromkeys(got, 0.0) for r, got in transmitted.items()}
        lost: dict[int, list[int]] = {r: [] for r in transmitted}
        record = self.frame(view, self._t)
        if self.conditions.ideal:
            return Served(allocation, transmitted, None, latency, lost, record.draws)
        deliveries: dict[int, dict[int, Delivery]] = {r: {} for r in transmitted}
        links = [(r, k, level) for r, got in transmitted.items() for k, level in got.items()]
        known = record.outcomes
        missing = [link for link in links if link not in known]
        if missing:
            r_, k_, level_ = (np.array(column, dtype=np.int64) for column in zip(*missing, strict=True))
            # Every new link's latency and loss at once (elementwise: the same numbers one at a time).
            ms = self.conditions.latency_ms(record.draws.jitter[r_, k_], view.costs[k_, level_],
                                            self.link.rate).tolist()
            gone = self.conditions.lost(record.draws.luck[r_, k_],
                                        np.linalg.norm(view.relative[r_, k_, :2, 3], axis=-1)).tolist()
            for (r, k, level), link_ms, is_lost in zip(missing, ms, gone, strict=True):
                known[r, k, level] = None if is_lost else (link_ms, self._delivery(view, k, level, link_ms))
        for r, k, level in links:
            outcome = known[r, k, level]
            if outcome is None:
                lost[r].append(k)
            else:
                latency[r][k], deliveries[r][k] = outcome
        return Served(allocation, transmitted, deliveries, latency, lost, record.draws)

    # ------------------------------------------------------------------------------------ late data
    def _delivery(self, view: FrameView, sender: int, level: int, latency_ms: float) -> Delivery:
        """What ``sender``'s message carries after ``latency_ms``: its data of the latest frame captured at least
        the conditions' staleness for that delay before this one (within the history kept), at the pose it
        reported then, and how old those data are."""
        cav_id = view.ids[sender]
        oldest = 0 if self._episode is not None else self._t - len(self._history) + 1  # the oldest frame held
        first = max(self._t - self.conditions.history, oldest, 0)
        t = delayed_frame(lambda f: self._past(f).frame.timestamp, first, self._t,
                          self.conditions.stale_ms(latency_ms) / 1000.0, lambda f: cav_id in self._past(f).index)
        past = self._past(t)
        index = past.index[cav_id]
        record = self.frame(past, t)
        if record.reported is None:  # one report per sender and frame, whoever receives it
            record.reported = record.draws.reported_poses(np.stack([past.frame.cavs[i].pose for i in past.ids]))
        kind = self.levels.kind(level)
        age_ms = (view.frame.timestamp - past.frame.timestamp) * 1000.0
        velocities = past.velocities[index] if kind in self.velocities_with and past.velocities is not None \
            else None
        return Delivery(kind, past.state, index, record.reported[index],
                        self.levels.fraction(level) if kind == "sparse" else None, age_ms, velocities,
                        self._previous(past, t, cav_id) if self.feature_flow and kind != "boxes" else None)

    def _previous(self, past: FrameView, t: int, cav_id: str) -> Previous | None:
        """The sender's frame before ``t`` as its feature flow needs it (None at an episode's first frame, or
        where the sender was not in it)."""
        before = self._past(t - 1) if t > 0 else None
        if before is None or cav_id not in before.index:
            return None
        now_pose, then_pose = past.frame.cavs[cav_id].pose, before.frame.cavs[cav_id].pose
        return Previous(before.state, before.index[cav_id], relative(now_pose, then_pose),
                        (past.frame.timestamp - before.frame.timestamp) * 1000.0)

    def _past(self, t: int) -> FrameView | None:
        """Frame ``t`` of this episode, if still held (all of a pre-rolled episode; the recent ones live)."""
        if self._episode is not None:
            return self._episode[t]
        back = self._t - t
        return self._history[-1 - back] if back < len(self._history) else None
