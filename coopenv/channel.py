"""The V2X channel, one stage of the step: which requests the budget serves, and what each served message meets
on its way under the channel conditions (:mod:`coopenv.conditions`): loss, latency and the sender's pose error.

:meth:`Channel.serve` takes a frame's :class:`~coopenv.observation.FrameView` and the step's :class:`Requests`
and returns :class:`Served`. Requests are served cheapest first within the receiver's byte budget, handshakes
first (:func:`coopenv.comm.allocate`), or on one medium shared by the vehicles in range (``shared_channel``:
broadcasts sent once, what does not fit queued for later frames, :mod:`coopenv.medium`). Under non-ideal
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
from dataclasses import dataclass, field, replace

import numpy as np

from coopenv.backends import Delivery, Previous
from coopenv.comm import Allocation, Link, MessageLevels, PayloadSizes, allocate
from coopenv.conditions import Conditions, FrameDraws
from coopenv.medium import Backlog, Message, schedule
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
    messages; ``draws``: the frame's draws of the conditions. With a memory, per receiver the partners' last
    messages fused again (``held``: no newer one arrived) and what arrived, to keep (``kept``, by receiver and
    sender id, with the frame's timestamp). On the shared medium also per receiver the
    senders whose message this frame asked for waits in their queue (``queued``), the medium's bytes on the air
    this frame and waiting after it in the receiver's group (``medium``), and the queue to keep (``backlog``)."""

    allocation: Allocation
    transmitted: dict[int, dict[int, int]]
    deliveries: dict[int, dict[int, Delivery]] | None
    latency_ms: dict[int, dict[int, float]]
    lost: dict[int, list[int]]
    draws: FrameDraws
    queued: dict[int, list[int]] = field(default_factory=dict)
    backlog: Backlog | None = None
    medium: dict[int, tuple[int, int]] = field(default_factory=dict)
    sent_bytes: dict[int, dict[int, int]] = field(default_factory=dict)
    held: dict[int, dict[int, Delivery]] = field(default_factory=dict)
    kept: dict[tuple[str, str], tuple[Delivery, float]] = field(default_factory=dict)

    def link_bytes(self, receiver: int, sender: int, costs) -> int:
        """Bytes of what ``sender`` transmitted to ``receiver`` this frame (a queued message costs what it did
        when asked for; ``costs``: the frame's (n, levels) bytes per level)."""
        held = self.sent_bytes.get(receiver, {})
        return int(held[sender]) if sender in held else int(costs[sender][self.transmitted[receiver][sender]])

    def on_air(self, receiver: int) -> tuple[int, int]:
        """The bytes on the air in ``receiver``'s medium this frame and left in its queues after it (per receiver:
        the bytes it took in, and none)."""
        return self.medium.get(receiver, (int(self.allocation.bytes[receiver]), 0))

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
    change since the sender's previous frame (the previous frame's state goes with each map delivery). On the
    ``shared`` medium each sender queues at most ``queue_bytes`` (one frame of the link by default). With a
    ``memory`` of some frames a receiver fuses a partner's last message again, older, for that many frames while
    nothing newer arrives from it."""

    def __init__(self, link: Link, levels: MessageLevels, conditions: Conditions, payload: PayloadSizes,
                 shared: bool = False, velocities_with: Sequence[str] = (), feature_flow: bool = False,
                 queue_bytes: int | None = None, memory: int = 0):
        self.link = link
        self.memory = int(memory)
        # (receiver, sender id): the last delivery, the frame it arrived in and that frame's timestamp
        self._held: dict[tuple[str, str], tuple[Delivery, int, float]] = {}
        self.queue_bytes = link.frame_bytes if queue_bytes is None else int(queue_bytes)
        self._backlog = Backlog()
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
        self._backlog = Backlog()
        self._held = {}
        self._history = deque(maxlen=self.conditions.history + 1 + self.feature_flow)  # + the frame before

    def snapshot(self) -> tuple:
        """What a step changes in a pre-rolled episode (the frame, the queue, the memory), to :meth:`restore`."""
        return self._t, self._backlog, dict(self._held)

    def restore(self, snapshot: tuple) -> None:
        self._t, self._backlog, held = snapshot
        self._held = dict(held)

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
        """Serve ``requests`` on the current frame for the live ``receivers`` (frame indices): per receiver,
        cheapest first within its budget (handshakes first), or on the shared medium (:mod:`coopenv.medium`);
        then, under the conditions, lose some messages and deliver the others late, at the poses their senders
        reported. Changes nothing: :meth:`commit` keeps the medium's queue after a step."""
        served = self._serve_medium(view, requests, receivers) if self.shared else \
            self._serve_per_receiver(view, requests, receivers)
        return self._with_memory(view, served, receivers) if self.memory else served

    def _serve_per_receiver(self, view: FrameView, requests: Requests, receivers: Sequence[int]) -> Served:
        """:meth:`serve` with a budget per receiver."""
        allocation = allocate(requests.receivers, requests.costs, view.handshake_in, self.link.frame_bytes)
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
        outcomes = self._outcomes(view, links)
        for r, k, level in links:
            outcome = outcomes[r, k, level]
            if outcome is None:
                lost[r].append(k)
            else:
                latency[r][k], deliveries[r][k] = outcome
        return Served(allocation, transmitted, deliveries, latency, lost, record.draws)

    def commit(self, served: Served) -> None:
        """After a step: the shared medium's queue becomes what ``served`` left waiting, and the memory holds the
        messages that arrived (those older than the memory are let go)."""
        if served.backlog is not None:
            self._backlog = served.backlog
        if self.memory:
            for key, (delivery, at_s) in served.kept.items():
                self._held[key] = (delivery, self._t, at_s)
            self._held = {key: held for key, held in self._held.items() if self._t - held[1] < self.memory}

    def _with_memory(self, view: FrameView, served: Served, receivers: Sequence[int]) -> Served:
        """``served`` with every partner's last message held again, as old as it now is, where nothing newer
        arrived from it this frame (lost or not asked for) and it arrived at most ``memory`` frames ago."""
        ids, now_s = view.ids, float(view.frame.timestamp)
        kept, held = {}, {r: {} for r in receivers}
        for r in receivers:
            for k in served.arrived(r):
                delivery = served.deliveries[r][k] if served.deliveries is not None else \
                    self._outcome(view, r, k, served.transmitted[r][k])[1]
                kept[ids[r], ids[k]] = (delivery, now_s)
            for k in view.slots[r][view.slots[r] >= 0].tolist():
                entry = self._held.get((ids[r], ids[k]))  # commit lets go of what is older than the memory
                if (ids[r], ids[k]) in kept or entry is None:
                    continue
                delivery, _, at_s = entry
                held[r][k] = replace(delivery, age_ms=delivery.age_ms + (now_s - at_s) * 1000.0)
        deliveries = served.deliveries
        if deliveries is None and any(held.values()):  # the current data as deliveries, beside the held ones
            deliveries = {r: {k: kept[ids[r], ids[k]][0] for k in served.arrived(r)} for r in receivers}
        return replace(served, deliveries=deliveries, held=held, kept=kept)

    @property
    def backlog(self) -> Backlog:
        """The messages waiting in the senders' queues of the shared medium (none per receiver)."""
        return self._backlog

    def _outcomes(self, view: FrameView, links: Sequence[tuple[int, int, int]]
                  ) -> dict[tuple[int, int, int], tuple[float, Delivery] | None]:
        """Each (receiver, sender, level) link's outcome in the current frame: None if lost, else its latency
        (ms) and delivery; worked out once per frame and link (kept with the frame's view). Under ideal
        conditions nothing is lost and the data are the current frame's."""
        record = self.frame(view, self._t)
        known = record.outcomes
        missing = [link for link in dict.fromkeys(links) if link not in known]
        if missing and self.conditions.ideal:
            for r, k, level in missing:
                known[r, k, level] = (0.0, self._delivery(view, k, level, 0.0))
        elif missing:
            r_, k_, level_ = (np.array(column, dtype=np.int64) for column in zip(*missing, strict=True))
            # Every new link's latency and loss at once (elementwise: the same numbers one at a time).
            ms = self.conditions.latency_ms(record.draws.jitter[r_, k_], view.costs[k_, level_],
                                            self.link.rate).tolist()
            gone = self.conditions.lost(record.draws.luck[r_, k_],
                                        np.linalg.norm(view.relative[r_, k_, :2, 3], axis=-1)).tolist()
            for (r, k, level), link_ms, is_lost in zip(missing, ms, gone, strict=True):
                known[r, k, level] = None if is_lost else (link_ms, self._delivery(view, k, level, link_ms))
        return known

    def _outcome(self, view: FrameView, receiver: int, sender: int, level: int) -> tuple[float, Delivery] | None:
        """One link's outcome in the current frame (:meth:`_outcomes`)."""
        return self._outcomes(view, [(receiver, sender, level)])[receiver, sender, level]

    def _serve_medium(self, view: FrameView, requests: Requests, receivers: Sequence[int]) -> Served:
        """:meth:`serve` on the shared medium: the queued messages and the frame's new ones scheduled per group
        of vehicles in range (:func:`coopenv.medium.schedule`), the new ones that wait prepared now (their data
        are the ones asked for), those that leave the queue delivered older by the frames they waited."""
        new = self._new_messages(view, requests)
        group = view.group
        talking = (view.slots >= 0).any(axis=1)
        handshakes = self.payload.handshake(np.array([len(d) for d in view.ego_detections])) * talking
        sent, waiting, dropped, airtime = [], [], [], {}
        for g in np.unique(group).tolist():
            members = {view.ids[i] for i in np.flatnonzero(group == g).tolist()}
            plan = schedule([m for m in self._backlog.messages if m.sender in members],
                            [m for m in new if m.sender in members], int(handshakes[group == g].sum()),
                            self.link.frame_bytes, self.queue_bytes)
            sent += plan.sent
            waiting += plan.waiting
            dropped += plan.dropped
            airtime[g] = plan.airtime
        queued: dict[int, list[int]] = {r: [] for r in receivers}
        for m in waiting:
            for j in new.get(m, ()):
                queued[int(requests.receivers[j])].append(int(requests.senders[j]))
        # New messages that wait carry the data of this frame's links, prepared now.
        prepared = self._outcomes(view, [(view.index[r], view.index[m.sender], m.level)
                                         for m in waiting if m in new for r in m.receivers])
        waiting = [replace(m, outcomes=tuple(prepared[view.index[r], view.index[m.sender], m.level]
                                             for r in m.receivers)) if m in new else m for m in waiting]
        transmitted, deliveries, latency, lost, sent_bytes = self._arrivals(view, sent, set(new), receivers)
        on_air, gone = np.zeros(len(requests.costs), dtype=bool), np.zeros(len(requests.costs), dtype=bool)
        for m in sent:
            on_air[new.get(m, [])] = True
        for m in dropped:
            gone[new[m]] = True
        taken = view.handshake_in.astype(np.int64).copy()
        for m in sent:
            for receiver in m.receivers:
                if receiver in view.index:
                    taken[view.index[receiver]] += m.cost
        allocation = Allocation(on_air, taken, np.bincount(requests.receivers[gone], minlength=len(view.ids)))
        backlog = Backlog(tuple(sorted(waiting, key=lambda m: m.asked_s)))
        medium = {r: (airtime[group[r]], sum(m.cost for m in backlog.messages if m.sender in view.index
                                             and group[view.index[m.sender]] == group[r])) for r in receivers}
        return Served(allocation, transmitted, deliveries, latency, lost, self.frame(view, self._t).draws,
                      queued=queued, backlog=backlog, medium=medium, sent_bytes=sent_bytes)

    def _new_messages(self, view: FrameView, requests: Requests) -> dict[Message, list[int]]:
        """The frame's new messages, each with the requests it answers: a broadcast per sender and level of boxes
        or a full map, a unicast per sparse map (in request order)."""
        grouped: dict[tuple, list[int]] = {}
        for j, (r, k, level) in enumerate(zip(requests.receivers.tolist(), requests.senders.tolist(),
                                              requests.asked.tolist(), strict=True)):
            key = (k, level) if self.levels.kind(level) in ("boxes", "full") else (k, level, r)
            grouped.setdefault(key, []).append(j)
        now_s = float(view.frame.timestamp)
        return {Message(view.ids[key[0]], key[1], tuple(view.ids[requests.receivers[j]] for j in js),
                        int(requests.costs[js[0]]), now_s): js for key, js in grouped.items()}

    def _arrivals(self, view: FrameView, sent: Sequence[Message], fresh: set, receivers: Sequence[int]):
        """What the messages on the air this frame bring each live receiver: (transmitted levels, deliveries or
        None, latency, lost senders, bytes per link). A message asked for this frame meets this frame's links; one
        that waited arrives as prepared, older by its wait; of two from one sender the newer data count."""
        now_s, live = float(view.frame.timestamp), set(receivers)
        transmitted: dict[int, dict[int, int]] = {r: {} for r in receivers}
        arrivals: dict[int, dict[int, tuple[float, Delivery] | None]] = {r: {} for r in receivers}
        sent_bytes: dict[int, dict[int, int]] = {r: {} for r in receivers}
        waited_any = False
        for m in sent:
            k = view.index.get(m.sender)
            for position, receiver in enumerate(m.receivers):
                r = view.index.get(receiver)
                if k is None or r not in live:
                    continue  # the sender or the receiver has left the scene since it was asked for
                if m in fresh:
                    outcome = self._outcome(view, r, k, m.level)
                else:
                    waited_any = True
                    outcome = m.outcomes[position]
                    if outcome is not None:
                        waited_ms = (now_s - m.asked_s) * 1000.0
                        outcome = (outcome[0] + waited_ms, replace(outcome[1], age_ms=outcome[1].age_ms + waited_ms))
                if k not in transmitted[r] or _fresher(outcome, arrivals[r].get(k)):
                    transmitted[r][k], arrivals[r][k], sent_bytes[r][k] = m.level, outcome, m.cost
        deliveries = None if self.conditions.ideal and not waited_any else {r: {} for r in receivers}
        latency: dict[int, dict[int, float]] = {r: {} for r in receivers}
        lost: dict[int, list[int]] = {r: [] for r in receivers}
        for r, got in arrivals.items():
            for k, outcome in got.items():
                if outcome is None:
                    lost[r].append(k)
                    continue
                latency[r][k] = outcome[0]
                if deliveries is not None:
                    deliveries[r][k] = outcome[1]
        return transmitted, deliveries, latency, lost, sent_bytes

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


def _fresher(outcome, held) -> bool:
    """Whether a second message from one sender in one frame replaces the first: it arrived and carries newer data."""
    return outcome is not None and (held is None or outcome[1].age_ms < held[1].age_ms)
