"""Baseline request policies. Each reads one agent's observation (flat, or a Dict's ``vector``) and returns
its action: a request level per partner slot (0 nothing, 1 boxes, then the sparse sizes ascending, last the
full map; see :class:`coopenv.comm.MessageLevels`), or, with ``action_mode="whom"``, 1 for the partners to
ask for their full map. Which levels exist, and what each costs, the policies read from the observation
(each level's cost over the budget left after the handshakes; -1 where a level does not exist).

    policy = make_policy("knapsack")
    action = policy.act(observation)           # also: policy(observation, action_space)

The budget-aware ones (``where2comm``, ``where2comm-fresh``, ``when2com``, ``knapsack``, ``oldest-first``)
never ask for more than fits.
"""

from __future__ import annotations

import numpy as np

from coopenv.comm import BOXES, NOTHING
from coopenv.observation import COSTS, SLOT, slot_features

__all__ = ["Policy", "POLICIES", "make_policy", "policy_names"]

_VALID, _NOVELTY, _MEAN_SCORE = SLOT.index("valid"), SLOT.index("novelty"), SLOT.index("mean_score")
_LATENCY, _AGE, _WAITING = SLOT.index("latency"), SLOT.index("age"), SLOT.index("waiting")


def _costs(slots: np.ndarray) -> np.ndarray:
    """(K, L) cost of every level (nothing first, at 0) of each slot, the levels the environment has."""
    costs = slots[:, COSTS]
    valid = slots[:, _VALID] > 0
    count = 1 + int((costs[valid][0] >= 0).sum()) if valid.any() else 1 + int((costs[0] >= 0).sum())
    return np.concatenate([np.zeros((len(slots), 1)), costs[:, :count - 1]], axis=1)


class Policy:
    """A request policy: :meth:`levels` maps the slots' features (and each level's cost) to levels; :meth:`act`
    formats them."""

    name = "policy"

    def __init__(self, action_mode: str = "levels", seed: int | None = 0):
        if action_mode not in ("levels", "whom"):
            raise ValueError(f"action_mode must be 'levels' or 'whom', got {action_mode!r}")
        self.action_mode = action_mode
        self.rng = np.random.default_rng(seed)

    def levels(self, slots: np.ndarray, costs: np.ndarray) -> np.ndarray:
        """(K,) levels from the (K, len(SLOT)) slot features and the (K, L) cost of each level."""
        raise NotImplementedError

    def act(self, observation) -> np.ndarray:
        slots = slot_features(observation)
        costs = _costs(slots)
        full = costs.shape[1] - 1
        levels = np.where(slots[:, _VALID] > 0, self.levels(slots, costs), NOTHING).astype(np.int64)
        return (levels == full).astype(np.int8) if self.action_mode == "whom" else levels

    def __call__(self, observation, action_space=None) -> np.ndarray:
        return self.act(observation)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Constant(Policy):
    """The same request from every partner: ``none``, ``boxes`` (late fusion from all), ``all-full``."""

    def __init__(self, kind: str, **kwargs):
        super().__init__(**kwargs)
        self.kind = kind
        self.name = {"nothing": "none", "boxes": "boxes", "full": "all-full"}[kind]

    def levels(self, slots, costs):
        level = {"nothing": NOTHING, "boxes": BOXES, "full": costs.shape[1] - 1}[self.kind]
        return np.full(len(slots), level)


class RandomLevels(Policy):
    """A uniformly random level per slot (seeded); in "whom" mode, full map or nothing."""

    name = "random"

    def levels(self, slots, costs):
        full = costs.shape[1] - 1
        if self.action_mode == "whom":
            return np.where(self.rng.integers(0, 2, len(slots)) > 0, full, NOTHING)
        return self.rng.integers(0, full + 1, len(slots))


class NearestK(Policy):
    """The full map of the ``k`` nearest partners (slots are ordered nearest first)."""

    def __init__(self, k: int = 1, **kwargs):
        super().__init__(**kwargs)
        self.k = k
        self.name = f"nearest-{k}"

    def levels(self, slots, costs):
        valid = np.flatnonzero(slots[:, _VALID] > 0)[: self.k]
        out = np.zeros(len(slots), dtype=np.int64)
        out[valid] = costs.shape[1] - 1
        return out


class Where2comm(Policy):
    """Where2comm-style: a sparse map (the cells the receiver's request map and the partner's confidence pick)
    from every partner, the largest size that fits them all within the budget (in "whom" mode, full maps from
    as many partners as fit, nearest first)."""

    name = "where2comm"

    def levels(self, slots, costs):
        out = np.zeros(len(slots), dtype=np.int64)
        valid = np.flatnonzero(slots[:, _VALID] > 0)
        full = costs.shape[1] - 1
        if self.action_mode == "whom":
            return _greedy(out, valid, costs, (full,))
        for level in range(full - 1, BOXES, -1):  # the sparse sizes, largest first
            if costs[valid, level].sum() <= 1.0:
                out[valid] = level
                return out
        return _greedy(out, valid, costs, (2,) if full > 2 else ())


class FreshWhere2comm(Policy):
    """Where2comm that reads each link's delay: from every partner, the largest sparse map whose data would
    arrive within the frame (the link's delay plus the map's airtime, at least its cost over the budget, at
    most one frame), nothing where even the smallest would arrive two frames old; the largest are shrunk first
    until all fit the budget. Where the handshake itself takes a frame (the default channel's fixed 100 ms),
    every level's data are that old whatever is asked, and every level counts as in time. On the shared medium it
    reads the queues too: a partner whose message for the receiver still waits in its queue is asked nothing (that
    message arrives first, and a second would wait behind it). In "whom" mode, the full maps that arrive within
    the frame, nearest first."""

    name = "where2comm-fresh"

    def levels(self, slots, costs):
        out = np.zeros(len(slots), dtype=np.int64)
        valid = np.flatnonzero((slots[:, _VALID] > 0) & (slots[:, _WAITING] == 0))
        full = costs.shape[1] - 1
        delay = slots[:, _LATENCY, None]  # frames
        in_time = (delay + costs <= 1.0) | (delay >= 1.0)  # (K, L): the level's data arrive no older than they must
        if self.action_mode == "whom":
            return _greedy(out, [s for s in valid if in_time[s, full]], costs, (full,))
        for s in valid:
            fresh = [level for level in range(BOXES + 1, full) if in_time[s, level]]
            out[s] = fresh[-1] if fresh else NOTHING
        while costs[valid, out[valid]].sum() > 1.0:
            s = valid[np.argmax(out[valid])]
            out[s] = out[s] - 1 if out[s] > BOXES + 1 else NOTHING
        return out


class When2com(Policy):
    """When2com-style: ask the partners whose handshake score (the share of their boxes new to the
    receiver) beats ``threshold``, best score first, each for the richest level that still fits."""

    name = "when2com"

    def __init__(self, threshold: float = 0.1, **kwargs):
        super().__init__(**kwargs)
        self.threshold = threshold

    def levels(self, slots, costs):
        out = np.zeros(len(slots), dtype=np.int64)
        score = slots[:, _NOVELTY]
        chosen = [s for s in np.argsort(-score, kind="stable") if slots[s, _VALID] > 0 and score[s] > self.threshold]
        full = costs.shape[1] - 1
        return _greedy(out, chosen, costs, (full,) if self.action_mode == "whom" else range(full, NOTHING, -1))


class Knapsack(Policy):
    """A greedy knapsack on estimated value per byte: value = the partner's novelty (plus a little of its
    confidence, so that a partner with no new boxes is still worth its boxes) times how much of it a level
    carries (boxes 0.6, a map 0.6 + 0.4 x (its bytes / the full map's) ** 0.25: the full map 1); one level
    per partner, within the budget."""

    name = "knapsack"

    def levels(self, slots, costs):
        out = np.zeros(len(slots), dtype=np.int64)
        worth = slots[:, _NOVELTY] + 0.05 * slots[:, _MEAN_SCORE]
        full = costs.shape[1] - 1
        levels = (full,) if self.action_mode == "whom" else range(BOXES, full + 1)
        items = []
        for s in np.flatnonzero((slots[:, _VALID] > 0) & (worth > 0)):
            for level in levels:
                share = 0.6 if level == BOXES else \
                    0.6 + 0.4 * (costs[s, level] / max(costs[s, full], 1e-9)) ** 0.25
                items.append((worth[s] * share / max(costs[s, level], 1e-9), s, level))
        spent = 0.0
        for _, s, level in sorted(items, key=lambda item: -item[0]):
            if out[s] != NOTHING:
                continue
            if spent + costs[s, level] <= 1.0:
                out[s], spent = level, spent + costs[s, level]
        return out


class OldestFirst(Policy):
    """An age-of-information rule: ask the one partner whose last data are oldest (the slot's ``age``; ties
    nearest first) for the largest sparse map that fits the budget, the others for nothing; with a ``memory``
    the receiver keeps fusing what each sent, so the partners take turns (in "whom" mode, that partner's full
    map if it fits)."""

    name = "oldest-first"

    def levels(self, slots, costs):
        out = np.zeros(len(slots), dtype=np.int64)
        valid = np.flatnonzero(slots[:, _VALID] > 0)
        if not len(valid):
            return out
        oldest = valid[np.argmax(slots[valid, _AGE])]  # argmax keeps the first (nearest) of equal ages
        full = costs.shape[1] - 1
        levels = (full,) if self.action_mode == "whom" else range(full - 1, BOXES, -1)
        return _greedy(out, [oldest], costs, levels)


def _greedy(out: np.ndarray, slots, costs: np.ndarray, levels) -> np.ndarray:
    """For each slot in order, the first of ``levels`` that still fits the budget (costs are its shares)."""
    spent = 0.0
    levels = tuple(levels)
    for s in slots:
        for level in levels:
            if spent + costs[s, level] <= 1.0:
                out[s], spent = level, spent + costs[s, level]
                break
    return out


POLICIES = {
    "none": lambda **kw: Constant("nothing", **kw),
    "all-full": lambda **kw: Constant("full", **kw),
    "boxes": lambda **kw: Constant("boxes", **kw),
    "random": RandomLevels,
    "nearest-1": lambda **kw: NearestK(1, **kw),
    "nearest-2": lambda **kw: NearestK(2, **kw),
    "where2comm": Where2comm,
    "where2comm-fresh": FreshWhere2comm,
    "when2com": When2com,
    "knapsack": Knapsack,
    "oldest-first": OldestFirst,
}


def policy_names() -> list[str]:
    return list(POLICIES)


def make_policy(name: str, action_mode: str = "levels", seed: int | None = 0) -> Policy:
    """A baseline by name (see :func:`policy_names`)."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; known: {', '.join(POLICIES)}")
    return POLICIES[name](action_mode=action_mode, seed=seed)
