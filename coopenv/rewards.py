"""Rewards: what a receiver's requests bought, minus what the bytes cost.

A reward is a sum of named terms (highway-env's ``_rewards()`` convention: each term weighted by the
config key of the same role), computed from a step's :class:`Outcome`:

    gain     quality(fused) - quality(ego only)
    bytes    - cost_weight * bytes / budget       (default cost_weight 0: the budget is the constraint)
    dropped  - drop_penalty * dropped requests

Quality is each receiver's detection quality (:mod:`coopenv.quality`). With ``team`` every agent gets the mean.

A new term is one entry in :meth:`Reward.terms` (and its weight in the constructor); the environment puts
every term in ``infos[agent]["reward_<term>"]`` (and ``env.details()[agent]["reward_terms"]``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from perception.utils.validation import non_negative_number

__all__ = ["Outcome", "Reward", "checked", "rewards"]


@dataclass(frozen=True)
class Outcome:
    """What one step's requests bought, one entry per live receiver: its quality with what it was served and
    alone, the bytes it took in (handshakes included), its budget and how many of its requests were dropped."""

    quality: np.ndarray
    quality_ego: np.ndarray
    bytes: np.ndarray
    budget: int
    dropped: np.ndarray


class Reward:
    """The default reward: the quality gain within the hard budget, an optional price on bytes
    (``cost_weight``, lambda, per budget spent; 0 by default, see docs/environment.md for the measurements
    behind it) and a penalty per dropped request; ``team`` gives every agent the mean. Subclass and extend
    :meth:`terms` to add a term; the environment takes an instance as ``reward=``."""

    def __init__(self, cost_weight: float = 0.0, drop_penalty: float = 0.1, team: bool = False):
        self.cost_weight = non_negative_number(cost_weight, "cost_weight")  # a negative price would pay for bytes
        self.drop_penalty = non_negative_number(drop_penalty, "drop_penalty")
        if not isinstance(team, bool | np.bool_):
            raise ValueError(f"team_reward must be True or False, got {team!r}")
        self.team = bool(team)

    def terms(self, outcome: Outcome) -> dict[str, np.ndarray]:
        """Each named term, (A,) per receiver, already weighted; the reward is their sum."""
        return {
            "gain": np.asarray(outcome.quality, float) - np.asarray(outcome.quality_ego, float),
            "bytes": -(self.cost_weight * np.asarray(outcome.bytes, float) / outcome.budget),
            "dropped": -(self.drop_penalty * np.asarray(outcome.dropped, float)),
        }

    def __call__(self, outcome: Outcome) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(A,) rewards and the terms they sum (with ``team``, each term is the team's mean)."""
        terms = self.terms(outcome)
        total = sum(terms.values())
        if self.team and len(total):
            return np.full_like(total, total.mean()), {name: np.full_like(t, t.mean()) for name, t in terms.items()}
        return total, terms

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(cost_weight={self.cost_weight}, drop_penalty={self.drop_penalty}, "
                f"team={self.team})")


def checked(reward: Reward, result, agents: int) -> tuple[np.ndarray, Mapping[str, np.ndarray]]:
    """``reward``'s ``(rewards, terms)`` for ``agents`` live agents, after checking that the rewards and each
    term hold one finite number per agent (``ValueError`` naming the reward's class otherwise)."""
    name = type(reward).__name__
    if not isinstance(result, tuple) or len(result) != 2:
        raise ValueError(f"{name} must return (rewards, terms), got {type(result).__name__}")
    rewards, terms = result
    if not isinstance(terms, Mapping):
        raise ValueError(f"{name} must return its terms as a dict of name -> one value per agent, "
                         f"got {type(terms).__name__}")
    for what, values in (("rewards", rewards), *((f"term {key!r}", term) for key, term in terms.items())):
        array = np.asarray(values)
        if array.shape != (agents,):
            raise ValueError(f"{name} gave {what} of shape {array.shape}; the step has {agents} live agents, "
                             f"one value each")
        if array.dtype.kind not in "biuf":
            raise ValueError(f"{name} gave {what} that are not numbers (dtype {array.dtype})")
        if not np.isfinite(array).all():
            raise ValueError(f"{name} gave {what} with NaN or infinite values: {array.tolist()}")
    return np.asarray(rewards), terms


def rewards(fused: np.ndarray, ego_quality: np.ndarray, taken_bytes: np.ndarray, budget: int, dropped: np.ndarray,
            cost_weight: float = 0.0, drop_penalty: float = 0.1, team: bool = False) -> np.ndarray:
    """(A,) default rewards from each receiver's fused and ego-only quality, the bytes it took in and its
    dropped requests (:class:`Reward` without the terms)."""
    return Reward(cost_weight, drop_penalty, team)(Outcome(fused, ego_quality, taken_bytes, budget, dropped))[0]
