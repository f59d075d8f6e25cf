"""Pre-rolled episodes: the per-frame work of whole episodes (traffic, LiDAR, the detector's encoding and
every vehicle's own detections), kept by seed so that revisiting an episode costs no simulation; and the
:class:`FusionMemo` of what receivers fused in them, so that revisiting a request costs a lookup.

Traffic is exogenous to communication -- what a CAV requests never changes where vehicles drive -- so an
episode's frames and per-frame detector work are a function of its seed alone, and serving them from here
gives exactly what a live run would. One cache may be shared by several environments that use the same
detector (e.g. a budget sweep), as what it holds does not depend on the budget or the policy.

Fusion in a pre-rolled episode is a function of the frame, the receiver and what reached it (each sender's
kind and fraction, the frame its data was captured in and the pose it reported), so an environment keeps the
fused detections and their quality by exactly that key (:class:`FusionMemo`): reinforcement learning revisits
a fixed pool of episodes, and a settled policy repeats its requests.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass

import numpy as np

from perception.datasets.scene import Frame
from perception.models.head import Detections
from perception.utils.validation import integer

__all__ = ["FramePrep", "EpisodeCache", "FusionMemo"]


@dataclass(frozen=True, eq=False)
class FramePrep:
    """A frame and the detector's work on it: per-frame state, every vehicle's own detections, ground truth
    (boxes, labels) in each vehicle's frame, and each one's ego-only quality."""

    frame: Frame
    state: object
    ego_detections: list[Detections]
    ground_truth: list[tuple[np.ndarray, np.ndarray]]
    ego_quality: np.ndarray


class EpisodeCache:
    """At most ``capacity`` episodes of :class:`FramePrep`, least recently used out, for one ``owner`` (the
    detector and scoring they were computed with; a cache refuses to serve another)."""

    def __init__(self, capacity: int):
        self.capacity = integer(capacity, "capacity", 1)
        self._episodes: OrderedDict[Hashable, list[FramePrep]] = OrderedDict()
        self.owner: Hashable | None = None

    def __len__(self) -> int:
        return len(self._episodes)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._episodes

    def keys(self) -> list:
        return list(self._episodes)

    def bind(self, owner: Hashable) -> None:
        """Tie the cache to what computed its contents; another owner is an error."""
        if self.owner is None:
            self.owner = owner
        elif self.owner != owner:
            raise ValueError(f"this episode cache holds work of {self.owner!r}, not {owner!r}")

    def get(self, key: Hashable, roll: Callable[[], list[FramePrep]]) -> list[FramePrep]:
        """The episode ``key``, rolled with ``roll()`` if not held yet."""
        if key not in self._episodes:
            self._episodes[key] = roll()
            while len(self._episodes) > self.capacity:
                self._episodes.popitem(last=False)
        self._episodes.move_to_end(key)
        return self._episodes[key]


class FusionMemo:
    """At most ``capacity`` entries, least recently used out: exact, hashable keys (what a receiver fused in a
    pre-rolled frame) to what fusing gave. Counts its ``hits`` and ``misses``; ``capacity`` 0 keeps nothing."""

    def __init__(self, capacity: int):
        self.capacity = integer(capacity, "fusion_memo")
        self._entries: OrderedDict[Hashable, object] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._entries)

    def __bool__(self) -> bool:
        return self.capacity > 0

    def get(self, key: Hashable):
        """The entry of ``key`` (now the most recently used), or None."""
        value = self._entries.get(key)
        if value is None:
            self.misses += 1
            return None
        self._entries.move_to_end(key)
        self.hits += 1
        return value

    def put(self, key: Hashable, value) -> None:
        if self.capacity == 0:
            return
        self._entries[key] = value
        self._entries.move_to_end(key)
        while len(self._entries) > self.capacity:
            self._entries.popitem(last=False)

    def clear(self) -> None:
        """Forget every entry and reset the counts."""
        self._entries.clear()
        self.hits = self.misses = 0

    def stats(self) -> dict[str, int]:
        return {"entries": len(self._entries), "capacity": self.capacity, "hits": self.hits, "misses": self.misses}

    def __repr__(self) -> str:
        return f"FusionMemo({self.stats()})"
