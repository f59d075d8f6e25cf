"""The single-agent Gymnasium view: one ego vehicle chooses its requests; the other CAVs follow a fixed
policy. Registered as ``coopenv/CoopPerception-v0`` (intersection) and the variants
``coopenv/CoopPerceptionIntersection-v0``, ``...Highway-v0``, ``...Roundabout-v0`` and
``...Replay-v0`` (needs ``data_dir=``).

    import gymnasium, coopenv
    env = gymnasium.make("coopenv/CoopPerception-v0", budget="cv2x-7.2", others="nearest-1")
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym

from coopenv.baselines import make_policy, policy_names
from coopenv.coop_perception import CoopPerceptionEnv

__all__ = ["CoopPerceptionGym", "register_envs"]


class CoopPerceptionGym(gym.Env):
    """One ego of :class:`~coopenv.coop_perception.CoopPerceptionEnv`. ``ego``: its CAV id (default the first
    agent of each episode). ``others``: the other agents' policy, a baseline of :mod:`coopenv.baselines` by name
    ("none", "boxes", "all-full", "nearest-1", "knapsack", ...: ``coopenv.baselines.policy_names()``) or a
    callable ``(observation, action_space) -> action``. ``replay``: the scene must be a recording
    (``data_dir=``), as the Replay id asks. Every other keyword configures the parallel environment."""

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10}

    def __init__(self, ego: str | None = None, others: str | Callable = "none", render_mode: str | None = None,
                 replay: bool = False, **config):
        if replay and config.get("data_dir") is None:
            raise ValueError("coopenv/CoopPerceptionReplay-v0 replays a recording: give data_dir= (an OPV2V folder, "
                             "CODD files or a coopenv export)")
        self.parallel = CoopPerceptionEnv(render_mode=render_mode, **config)
        if isinstance(others, str):
            if others not in policy_names():
                raise ValueError(f"others must be one of {policy_names()} or a callable, got {others!r}")
            others = make_policy(others, action_mode=self.parallel.action_mode)
        if not callable(others):
            raise ValueError(f"others must be a policy name or a callable, got {type(others).__name__}")
        if ego is not None and ego not in self.parallel.possible_agents:
            raise ValueError(f"ego {ego!r} is not one of the scene's CAVs {self.parallel.possible_agents}")
        self.ego_choice, self.others = ego, others
        self.render_mode = render_mode
        self.observation_space = self.parallel.observation_space(self.parallel.possible_agents[0])
        self.action_space = self.parallel.action_space(self.parallel.possible_agents[0])
        self.ego: str | None = None
        self._observations: dict = {}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2 ** 31))
        self._observations, infos = self.parallel.reset(seed=seed)
        agents = self.parallel.agents
        if self.ego_choice is not None and self.ego_choice not in agents:
            raise ValueError(f"ego {self.ego_choice!r} is not in this episode; its CAVs are {agents}")
        self.ego = self.ego_choice or agents[0]
        return self._observations[self.ego], infos[self.ego]

    def step(self, action):
        if self.ego not in self.parallel.agents:
            raise RuntimeError("the episode is over for the ego; call reset()")
        actions = {agent: self.others(self._observations[agent], self.parallel.action_space(agent))
                   for agent in self.parallel.agents if agent != self.ego}
        actions[self.ego] = action
        self._observations, rewards, terminations, truncations, infos = self.parallel.step(actions)
        return (self._observations[self.ego], rewards[self.ego], terminations[self.ego], truncations[self.ego],
                infos[self.ego])

    def render(self):
        return self.parallel.render()

    def close(self):
        self.parallel.close()


_VARIANTS = {"": {}, "Intersection": {"scenario": "intersection"}, "Highway": {"scenario": "highway"},
             "Roundabout": {"scenario": "roundabout"}, "Replay": {"replay": True}}


def register_envs() -> None:
    """Register the Gymnasium ids (done on ``import coopenv``; safe to call again)."""
    for variant, kwargs in _VARIANTS.items():
        env_id = f"coopenv/CoopPerception{variant}-v0"
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="coopenv.gym_env:CoopPerceptionGym", kwargs=kwargs,
                         disable_env_checker=False)
