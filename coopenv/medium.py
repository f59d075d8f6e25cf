"""The shared V2X medium (``shared_channel=True``): one airtime per frame for every vehicle in range of the others,
a broadcast sent once for all who asked for it, and a bounded queue per sender for what a frame cannot carry.

DSRC (IEEE 802.11p) and C-V2X sidelink (3GPP Release 14, mode 4) are broadcast media: every vehicle within range
contends for the same channel, so what one pair sends is airtime no one nearby can use, and a frame carries at most
the link's rate for 100 ms (its ``frame_bytes``). The model, per frame and per group of vehicles linked by their
partner slots (the vehicles in range of each other, through one another):

- every sender's handshake goes on the air first, once for all its partners;
- a partner's boxes and its full map are the same bytes for every receiver: one broadcast serves all who asked;
  a sparse map is cut by its receiver's request map, so each is its own unicast;
- the messages still queued go first, oldest first, each that fits; then the frame's new messages cheapest first,
  each that fits and whose sender has nothing left waiting (a queue is first in, first out; ties in request
  order);
- a new message that does not fit waits in its sender's queue (at most ``queue_bytes`` a sender, one frame of
  airtime by default) and goes in a later frame, its data as old as they were when asked for plus the frames it
  waited; it is dropped only when its sender's queue is full or it could never fit a frame.

802.11p queues each access category's frames in its MAC (EDCA) and C-V2X mode 4 holds a packet until the next
resource its semi-persistent scheduling reserved (every 100 ms); both send late rather than discard, until a
queue overflows. The medium keeps no state between frames but the queue (:class:`Backlog`), which the
environment commits after each step (a preview leaves it as it was).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Message", "Backlog", "Schedule", "domains", "schedule"]


@dataclass(frozen=True, eq=False)
class Message:
    """One transmission on the medium: ``sender``'s message of ``level`` for ``receivers`` (CAV ids; one for a
    unicast, every receiver that asked for a broadcast), ``cost`` bytes, asked for in the frame of timestamp
    ``asked_s``; ``outcomes``: per receiver what the channel prepared for it when it was asked for (opaque here:
    :class:`coopenv.channel.Channel` keeps each link's loss or latency and delivery)."""

    sender: str
    level: int
    receivers: tuple[str, ...]
    cost: int
    asked_s: float
    outcomes: tuple = ()


@dataclass(frozen=True)
class Backlog:
    """The messages waiting in the senders' queues, oldest first."""

    messages: tuple[Message, ...] = ()

    @property
    def bytes(self) -> int:
        return sum(m.cost for m in self.messages)


@dataclass(frozen=True)
class Schedule:
    """One group's frame on the medium: the messages sent (from the queue first), those left waiting (the backlog
    after the frame), those dropped, and the bytes on the air (handshakes included)."""

    sent: tuple[Message, ...]
    waiting: tuple[Message, ...]
    dropped: tuple[Message, ...]
    airtime: int


def domains(slots: np.ndarray) -> np.ndarray:
    """(n,) the medium each vehicle shares: the connected groups of the graph whose edges are the (n, K) partner
    ``slots`` (-1 empty), numbered by their first vehicle."""
    n = len(slots)
    group = np.arange(n)

    def root(i: int) -> int:
        while group[i] != i:
            group[i] = group[group[i]]
            i = group[i]
        return i

    for i in range(n):
        for k in slots[i][slots[i] >= 0].tolist():
            a, b = root(i), root(k)
            if a != b:
                group[max(a, b)] = min(a, b)
    return np.array([root(i) for i in range(n)], dtype=np.int64)


def schedule(queued: Sequence[Message], new: Sequence[Message], handshakes: int, frame_bytes: int,
             queue_bytes: int) -> Schedule:
    """One frame of one group's medium: ``handshakes`` bytes first, then the ``queued`` messages oldest first and
    the ``new`` ones cheapest first, each that fits in ``frame_bytes`` behind its sender's queue; the new ones
    that do not fit join their sender's queue while it holds at most ``queue_bytes``, the others (and any that
    could never fit a frame after the handshakes) are dropped."""
    if frame_bytes < 1 or queue_bytes < 0:
        raise ValueError(f"need frame_bytes >= 1 and queue_bytes >= 0, got {frame_bytes} and {queue_bytes}")
    room = frame_bytes - int(handshakes)
    left = room
    sent, waiting, dropped = [], [], []
    for m in sorted(queued, key=lambda m: m.asked_s):
        if m.cost <= left:
            sent.append(m)
            left -= m.cost
        else:
            waiting.append(m)
    backlog = {}
    for m in waiting:
        backlog[m.sender] = backlog.get(m.sender, 0) + m.cost
    for m in sorted(new, key=lambda m: m.cost):
        if m.cost <= left and not backlog.get(m.sender):  # a sender's queue is first in, first out
            sent.append(m)
            left -= m.cost
        elif m.cost <= room and backlog.get(m.sender, 0) + m.cost <= queue_bytes:
            waiting.append(m)
            backlog[m.sender] = backlog.get(m.sender, 0) + m.cost
        else:
            dropped.append(m)
    return Schedule(tuple(sent), tuple(waiting), tuple(dropped), int(handshakes) + sum(m.cost for m in sent))
