"""The clairvoyant request policy, for evaluation only: every frame it tries request sets on the environment itself
(:meth:`~coopenv.coop_perception.CoopPerceptionEnv.preview`: the step's own channel, detector, quality and reward,
against the ground truth) and keeps the best one, a bound on what a policy that sees only its observation reaches.

    policy = Clairvoyant()
    actions = policy.act_all(env, observations)     # what policies.compare.evaluate calls

Search, per frame. The starts are requesting nothing and the action of every deterministic baseline
(:data:`STARTS`); the best of them is kept, so the result is at least as good as each baseline on every frame (a
greedy ascent from nothing alone may stop below one: it ends where no single change improves). Two greedy ascents
follow, one from requesting nothing and one from the best start; each tries every partner slot at every other level
(raising or lowering it), one change at a time, moves to the best change while it strictly improves, and the better
end wins. Where each agent's reward depends on its own action alone
(:attr:`~coopenv.coop_perception.CoopPerceptionEnv.independent_rewards`) each agent climbs its own reward and one
preview tries a candidate of every agent at once; otherwise (a shared channel, a team reward, a backend that fuses
a batch as a whole) the search is on the joint action and the agents' mean reward, one agent's slot changed at a
time. A space of at most ``exact_limit`` actions (an agent's, or the joint one) is searched whole instead. Slots
without a partner stay at nothing.

With a ``horizon`` of H > 1 frames (the shared medium's queue and a receiver's memory carry a request's
consequences into later frames) the per-frame search above proposes, and the bound looks ahead: each candidate (the
per-frame best and every start) is stepped for real on a snapshot of the episode
(:meth:`~coopenv.coop_perception.CoopPerceptionEnv.snapshot`), then H - 1 frames follow, each with the best of the
starts by preview, and the candidate with the most mean reward over the H frames wins (the episode restored after
each): a one-step lookahead with a rollout of the best rule, a search over request sequences that stays within
tens of previews. Pre-rolled episodes only.

Cost per frame, with A live agents, V slots holding a partner and L levels: a preview per distinct start (at most
``1 + len(STARTS)``), then per round of an ascent V (L - 1) previews (every agent at once) or A V (L - 1) (joint),
less those scored already; an exact agent costs its space. Each preview fuses the receivers it asks for; in a
pre-rolled episode the fusion memo serves those it has fused already (most of a joint search's, and the step's).
On the oracle, four CAVs, default levels: 55-70 previews a frame with a budget per receiver, 100-120 shared.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
from gymnasium import spaces

from coopenv.baselines import Policy, make_policy, policy_names
from coopenv.coop_perception import CoopPerceptionEnv
from coopenv.observation import SLOT, slot_features
from perception.utils.validation import integer

__all__ = ["CLAIRVOYANT", "STARTS", "Clairvoyant"]

CLAIRVOYANT = "clairvoyant"
STARTS = tuple(name for name in policy_names() if name != "random")  # the deterministic baselines

Action = tuple[int, ...]
_VALID = SLOT.index("valid")


class Clairvoyant:
    """The clairvoyant bound (see the module). ``previews`` counts the environment previews it has made: its cost,
    each one a fusion of the live receivers (less what the fusion memo holds)."""

    name = CLAIRVOYANT

    def __init__(self, exact_limit: int = 64, starts: Sequence[str] = STARTS, horizon: int = 1):
        self.exact_limit = integer(exact_limit, "exact_limit", 1)
        self.horizon = integer(horizon, "horizon", 1)
        self.starts = tuple(starts)
        self._baselines: dict[str, list[Policy]] = {}
        self.previews = 0

    def act_all(self, env: CoopPerceptionEnv, observations: dict) -> dict[str, np.ndarray]:
        """Every live agent's action on ``env``'s current frame (``observations``: this frame's, by agent)."""
        agents = list(env.agents)
        choices = {a: _choices(env.action_space(a), observations[a]) for a in agents}
        starts = self._start_actions(env, observations, agents)
        search = self._independent if env.independent_rewards else self._joint
        chosen = search(env, agents, choices, starts)
        if self.horizon > 1:
            chosen = self._look_ahead(env, agents, [chosen, *starts])
        return {a: np.array(chosen[a], dtype=env.action_space(a).dtype) for a in agents}

    def __repr__(self) -> str:
        return f"Clairvoyant(exact_limit={self.exact_limit}, horizon={self.horizon})"

    # ------------------------------------------------------------------------------------ horizon
    def _look_ahead(self, env: CoopPerceptionEnv, agents: list[str], candidates: list[dict]) -> dict[str, Action]:
        """The first candidate with the most mean reward over the horizon (:meth:`_rollout`)."""
        values: dict[tuple, float] = {}
        for joint in candidates:
            key = _key(joint, agents)
            if key not in values:
                values[key] = self._rollout(env, joint)
        return max(candidates, key=lambda joint: values[_key(joint, agents)])

    def _rollout(self, env: CoopPerceptionEnv, joint: dict[str, Action]) -> float:
        """The agents' mean reward of stepping ``joint``, plus that of each of the next ``horizon - 1`` frames
        stepped with the best start there; the episode is restored after."""
        snapshot = env.snapshot()
        try:
            observations, rewards, *_ = env.step(_arrays(joint))
            self.previews += 1
            total = float(np.mean(list(rewards.values())))
            for _ in range(self.horizon - 1):
                if not env.agents:
                    break
                agents = list(env.agents)
                follow = self._best_joint(env, agents, self._start_actions(env, observations, agents), {})
                observations, rewards, *_ = env.step(_arrays(follow))
                self.previews += 1
                total += float(np.mean(list(rewards.values())))
        finally:
            env.restore(snapshot)
        return total

    # ------------------------------------------------------------------------------------ starts
    def _start_actions(self, env: CoopPerceptionEnv, observations: dict, agents: list[str]) -> list[dict]:
        """Requesting nothing, then each start baseline's action, as joint actions."""
        if env.action_mode not in self._baselines:
            self._baselines[env.action_mode] = [make_policy(n, action_mode=env.action_mode) for n in self.starts]
        nothing = {a: (0,) * env.partners for a in agents}
        return [nothing] + [{a: _tuple(p.act(observations[a])) for a in agents}
                            for p in self._baselines[env.action_mode]]

    # ------------------------------------------------------------------------------------ independent agents
    def _independent(self, env: CoopPerceptionEnv, agents: list[str], choices: dict[str, tuple[int, ...]],
                     starts: list[dict]) -> dict[str, Action]:
        """Each agent on its own reward: its whole space where small, else the better of greedy ascents from
        requesting nothing and from its best start."""
        scores: dict[str, dict[Action, float]] = {a: {} for a in agents}
        exact = {a for a in agents if math.prod(choices[a]) <= self.exact_limit}
        proposals = {a: _space(choices[a]) if a in exact else [s[a] for s in starts] for a in agents}
        self._score_each(env, agents, proposals, scores)
        best = {a: _best(proposals[a], scores[a]) for a in agents}
        climbing = [a for a in agents if a not in exact]
        origins = [{a: origin[a] if a in climbing else best[a] for a in agents} for origin in (starts[0], best)]
        ends = [self._climb_each(env, agents, climbing, origin, choices, scores) for origin in origins]
        return {a: _best([end[a] for end in ends], scores[a]) for a in agents}

    def _climb_each(self, env: CoopPerceptionEnv, agents: list[str], climbing: list[str], current: dict[str, Action],
                    choices: dict[str, tuple[int, ...]], scores: dict[str, dict[Action, float]]) -> dict[str, Action]:
        """Greedy ascent of each ``climbing`` agent from ``current`` (scored): its best neighbour while it improves."""
        current = dict(current)
        while climbing:
            proposals = {a: _neighbours(current[a], choices[a]) for a in climbing}
            self._score_each(env, agents, proposals, scores)
            moved = []
            for a in climbing:
                step = _best(proposals[a], scores[a])
                if scores[a][step] > scores[a][current[a]]:
                    current[a] = step
                    moved.append(a)
            climbing = moved
        return current

    def _score_each(self, env: CoopPerceptionEnv, agents: list[str], proposals: dict[str, list[Action]],
                    scores: dict[str, dict[Action, float]]) -> None:
        """Each agent's reward for its proposals not scored yet; preview k tries every agent's k-th (the others
        request nothing, which fuses nothing)."""
        todo = {a: [c for c in dict.fromkeys(proposals.get(a, ())) if c not in scores[a]] for a in agents}
        idle = (0,) * env.partners
        for k in range(max(map(len, todo.values()), default=0)):
            rewards = self._preview(env, {a: todo[a][k] if k < len(todo[a]) else idle for a in agents})
            for a in agents:
                if k < len(todo[a]):
                    scores[a][todo[a][k]] = rewards[a]

    # ------------------------------------------------------------------------------------ joint action
    def _joint(self, env: CoopPerceptionEnv, agents: list[str], choices: dict[str, tuple[int, ...]],
               starts: list[dict]) -> dict[str, Action]:
        """The joint action on the agents' mean reward: the whole joint space where small, else the better of
        greedy ascents from requesting nothing and from the best start, one agent's slot changed at a time."""
        scores: dict[tuple, float] = {}
        if math.prod(math.prod(choices[a]) for a in agents) <= self.exact_limit:
            every = itertools.product(*(_space(choices[a]) for a in agents))
            return self._best_joint(env, agents, [dict(zip(agents, c, strict=True)) for c in every], scores)
        best = self._best_joint(env, agents, starts, scores)
        ends = [self._climb_joint(env, agents, origin, choices, scores) for origin in (starts[0], best)]
        return self._best_joint(env, agents, ends, scores)

    def _climb_joint(self, env: CoopPerceptionEnv, agents: list[str], current: dict[str, Action],
                     choices: dict[str, tuple[int, ...]], scores: dict[tuple, float]) -> dict[str, Action]:
        """Greedy ascent from ``current``: the best joint action one agent's slot away, while that improves."""
        while True:
            neighbours = [{**current, a: n} for a in agents for n in _neighbours(current[a], choices[a])]
            if not neighbours:
                return current
            step = self._best_joint(env, agents, neighbours, scores)
            if scores[_key(step, agents)] <= scores[_key(current, agents)]:
                return current
            current = step

    def _best_joint(self, env: CoopPerceptionEnv, agents: list[str], candidates: list[dict],
                    scores: dict[tuple, float]) -> dict[str, Action]:
        """The first of ``candidates`` with the best mean reward (each previewed once)."""
        for joint in candidates:
            key = _key(joint, agents)
            if key not in scores:
                scores[key] = float(np.mean(list(self._preview(env, joint).values())))
        return max(candidates, key=lambda joint: scores[_key(joint, agents)])

    def _preview(self, env: CoopPerceptionEnv, joint: dict[str, Action]) -> dict[str, float]:
        self.previews += 1
        return env.preview(_arrays(joint))


def _arrays(joint: dict[str, Action]) -> dict[str, np.ndarray]:
    return {a: np.array(action, dtype=np.int64) for a, action in joint.items()}


def _choices(space: spaces.Space, observation) -> tuple[int, ...]:
    """Per slot, how many values the search tries: every level where a partner is, only nothing where none is."""
    counts = space.nvec.tolist() if isinstance(space, spaces.MultiDiscrete) else [2] * space.n
    valid = (slot_features(observation)[:, _VALID] > 0).tolist()
    return tuple(int(c) if v else 1 for c, v in zip(counts, valid, strict=True))


def _space(choices: tuple[int, ...]) -> list[Action]:
    """Every action, requesting nothing first."""
    return list(itertools.product(*(range(c) for c in choices)))


def _neighbours(action: Action, choices: tuple[int, ...]) -> list[Action]:
    """The actions one slot away: each slot at each other value."""
    return [action[:s] + (v,) + action[s + 1:] for s, c in enumerate(choices) for v in range(c) if v != action[s]]


def _best(actions: list[Action], scores: dict[Action, float]) -> Action:
    """The first of ``actions`` with the best score."""
    return max(actions, key=scores.__getitem__)


def _key(joint: dict[str, Action], agents: list[str]) -> tuple:
    return tuple(joint[a] for a in agents)


def _tuple(action) -> Action:
    return tuple(int(v) for v in np.asarray(action).tolist())
