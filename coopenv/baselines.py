"""Baseline request policies. Each reads one agent's observation (flat, or a Dict's ``vector``) and returns
its action: a request level per partner slot (0 nothing, 1 boxes, 2 sparse map, 3 full map), or, with
``action_mode="whom"``, 1 for the partners to ask for their full map.

    policy = make_policy("knapsack")
    action = policy.act(observation)           # also: policy(observation, action_space)

The budget-aware ones (``where2comm``, ``when2com``, ``knapsack``) read each level's cost, given in the
observation as a fraction of the budget left after the handshakes, and never ask for more than fits.
"""

from __future__ import annotations

import numpy as np

from coopenv.comm import BOXES, FULL, NOTHING, SPARSE
from coopenv.observation import SLOT, slot_features

__all__ = ["Policy", "POLICIES", "make_policy", "policy_names"]

_VALID, _NOVELTY, _MEAN_SCORE = SLOT.index("valid"), SLOT.index("novelty"), SLOT.index("mean_score")
_COST = {BOXES: SLOT.index("cost_boxes"), SPARSE: SLOT.index("cost_sparse"), FULL: SLOT.index("cost_full")}


class Policy:
    """A request policy: :meth:`levels` maps the slots' features to levels; :meth:`act` formats them."""

    name = "policy"

    def __init__(self, action_mode: str = "levels", seed: int | None = 0):
        if action_mode not in ("levels", "whom"):
            raise ValueError(f"action_mode must be 'levels' or 'whom', got {action_mode!r}")
        self.action_mode = action_mode
        self.rng = np.random.default_rng(seed)

    def levels(self, slots: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def act(self, observation) -> np.ndarray:
        slots = slot_features(observation)
        levels = np.where(slots[:, _VALID] > 0, self.levels(slots), NOTHING).astype(np.int64)
        return (levels == FULL).astype(np.int8) if self.action_mode == "whom" else levels

    def __call__(self, observation, action_space=None) -> np.ndarray:
        return self.act(observation)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Constant(Policy):
    """The same level from every partner: ``none``, ``boxes`` (late fusion from all), ``all-full``."""

    def __init__(self, level: int, **kwargs):
        super().__init__(**kwargs)
        self.level = level
        self.name = {NOTHING: "none", BOXES: "boxes", SPARSE: "all-sparse", FULL: "all-full"}[level]

    def levels(self, slots):
        return np.full(len(slots), self.level)


class RandomLevels(Policy):
    """A uniformly random level per slot (seeded)."""

    name = "random"

    def levels(self, slots):
        high = 2 if self.action_mode == "whom" else 4
        picks = self.rng.integers(0, high, len(slots))
        return np.where(picks > 0, FULL, NOTHING) if self.action_mode == "whom" else picks


class NearestK(Policy):
    """The full map of the ``k`` nearest partners (slots are ordered nearest first)."""

    def __init__(self, k: int = 1, level: int = FULL, **kwargs):
        super().__init__(**kwargs)
        self.k, self.level = k, level
        self.name = f"nearest-{k}"

    def levels(self, slots):
        valid = np.flatnonzero(slots[:, _VALID] > 0)[: self.k]
        out = np.zeros(len(slots), dtype=np.int64)
        out[valid] = self.level
        return out


class Where2comm(Policy):
    """Where2comm-style: a sparse map (the partner's most confident cells) from every partner, nearest
    first, as many as the budget holds."""

    name = "where2comm"

    def levels(self, slots):
        out = np.zeros(len(slots), dtype=np.int64)
        spent = 0.0
        for s in np.flatnonzero(slots[:, _VALID] > 0):
            cost = slots[s, _COST[SPARSE]]
            if spent + cost <= 1.0:
                out[s], spent = SPARSE, spent + cost
        return out


class When2com(Policy):
    """When2com-style: ask the partners whose handshake score (the share of their boxes new to the
    receiver) beats ``threshold``, best score first, each for the richest level that still fits."""

    name = "when2com"

    def __init__(self, threshold: float = 0.1, **kwargs):
        super().__init__(**kwargs)
        self.threshold = threshold

    def levels(self, slots):
        out = np.zeros(len(slots), dtype=np.int64)
        spent = 0.0
        score = slots[:, _NOVELTY]
        for s in np.argsort(-score, kind="stable"):
            if slots[s, _VALID] <= 0 or score[s] <= self.threshold:
                continue
            for level in ((FULL,) if self.action_mode == "whom" else (FULL, SPARSE, BOXES)):
                cost = slots[s, _COST[level]]
                if spent + cost <= 1.0:
                    out[s], spent = level, spent + cost
                    break
        return out


class Knapsack(Policy):
    """A greedy knapsack on estimated value per byte: value = the partner's novelty (plus a little of its
    confidence, so that a partner with no new boxes is still worth its boxes) times how much of it a level
    carries (boxes 0.6, sparse 0.85, full 1); one level per partner, within the budget."""

    name = "knapsack"
    SHARE = {BOXES: 0.6, SPARSE: 0.85, FULL: 1.0}

    def levels(self, slots):
        out = np.zeros(len(slots), dtype=np.int64)
        worth = slots[:, _NOVELTY] + 0.05 * slots[:, _MEAN_SCORE]
        levels = (FULL,) if self.action_mode == "whom" else (BOXES, SPARSE, FULL)
        items = [(worth[s] * self.SHARE[level] / max(slots[s, _COST[level]], 1e-9), s, level)
                 for s in np.flatnonzero(slots[:, _VALID] > 0) for level in levels if worth[s] > 0]
        spent = 0.0
        for _, s, level in sorted(items, key=lambda item: -item[0]):
            if out[s] != NOTHING:
                continue
            cost = slots[s, _COST[level]]
            if spent + cost <= 1.0:
                out[s], spent = level, spent + cost
        return out


POLICIES = {
    "none": lambda **kw: Constant(NOTHING, **kw),
    "all-full": lambda **kw: Constant(FULL, **kw),
    "boxes": lambda **kw: Constant(BOXES, **kw),
    "random": RandomLevels,
    "nearest-1": lambda **kw: NearestK(1, **kw),
    "nearest-2": lambda **kw: NearestK(2, **kw),
    "where2comm": Where2comm,
    "when2com": When2com,
    "knapsack": Knapsack,
}


def policy_names() -> list[str]:
    return list(POLICIES)


def make_policy(name: str, action_mode: str = "levels", seed: int | None = 0) -> Policy:
    """A baseline by name (see :func:`policy_names`)."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; known: {', '.join(POLICIES)}")
    return POLICIES[name](action_mode=action_mode, seed=seed)
