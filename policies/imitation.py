"""Behaviour cloning: start PPO from a baseline's actions, so that RL refines a heuristic instead of rediscovering
it from noisy rewards (kickstarting). The actor is fitted to the baseline's actions by cross-entropy, the critic to
the discounted returns those actions got, on the training scenes themselves.

    demos = demonstrations(make_policy("where2comm-fresh"), env_config, env_configs, seeds=range(8), gamma=0.0)
    clone(model.policy, demos)                    # then model.learn(...)

``coopenv train-policy --imitate NAME`` does both before PPO starts.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from coopenv.coop_perception import CoopPerceptionEnv

__all__ = ["Demonstrations", "demonstrations", "clone"]


@dataclass
class Demonstrations:
    """Every agent-step of the teacher's episodes: flat observations (N, D), actions (N, K) and the discounted
    return from each step on (N,)."""

    observations: np.ndarray
    actions: np.ndarray
    returns: np.ndarray

    def __len__(self) -> int:
        return len(self.actions)


def demonstrations(teacher, env_config: Mapping, env_configs: Sequence[Mapping] | None, seeds: Iterable[int],
                   gamma: float) -> Demonstrations:
    """The ``teacher``'s episodes of each seed in every copy's configuration (``env_config`` with each of
    ``env_configs``, as :func:`policies.sb3.make_vec_env` combines them), with returns discounted by ``gamma``.
    The copies share what ``env_config`` holds built (a backend, an episode cache:
    :func:`policies.sb3.shared_env_config` builds them from names)."""
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
    seeds = list(seeds)
    observations, actions, returns = [], [], []
    for variant in env_configs or [{}]:
        env = CoopPerceptionEnv(**{**env_config, **variant})
        if env.observation_mode != "flat":
            raise ValueError("imitation needs the flat observation (observation='flat')")
        for seed in seeds:
            episode = {}  # agent -> its (observation, action, reward) steps
            obs, _ = env.reset(seed=seed)
            while env.agents:
                acts = {agent: np.asarray(teacher.act(obs[agent])) for agent in env.agents}
                after, rewards, *_ = env.step(acts)
                for agent, action in acts.items():
                    episode.setdefault(agent, []).append((obs[agent], action, rewards[agent]))
                obs = after
            for steps in episode.values():
                to_go = 0.0
                for observation, action, reward in reversed(steps):
                    to_go = reward + gamma * to_go
                    observations.append(observation)
                    actions.append(action)
                    returns.append(to_go)
    if not actions:
        raise ValueError("the teacher's episodes have no agent-steps (no seeds, or no CAV in the scenes)")
    return Demonstrations(np.asarray(observations, np.float32), np.asarray(actions, np.int64),
                          np.asarray(returns, np.float32))


def clone(policy, demos: Demonstrations, updates: int = 6000, batch_size: int = 256, learning_rate: float = 1e-3,
          value_weight: float = 5.0, seed: int = 0) -> float:
    """Fit an SB3 ``ActorCriticPolicy`` to ``demos`` in place: the actor's log-likelihood of the teacher's actions
    plus ``value_weight`` x the critic's squared error on the returns, ``updates`` minibatches of Adam with a cosine
    schedule, in shuffled passes. Returns the share of the agent-steps whose deterministic action is the
    teacher's afterwards."""
    import torch

    if updates < 1 or batch_size < 1:
        raise ValueError(f"updates and batch_size must be at least 1, got {updates} and {batch_size}")
    observations = torch.as_tensor(demos.observations, device=policy.device)
    actions = torch.as_tensor(demos.actions, device=policy.device)
    returns = torch.as_tensor(demos.returns, device=policy.device)
    generator = torch.Generator().manual_seed(seed)
    optimiser = torch.optim.Adam(policy.parameters(), lr=learning_rate)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, updates)
    policy.set_training_mode(True)
    done = 0
    while done < updates:
        order = torch.randperm(len(demos), generator=generator).to(policy.device)
        for start in range(0, len(order), batch_size):
            batch = order[start:start + batch_size]
            values, log_prob, _ = policy.evaluate_actions(observations[batch], actions[batch])
            loss = -log_prob.mean() + value_weight * ((values.squeeze(-1) - returns[batch]) ** 2).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            done += 1
            if done == updates:
                break
    policy.set_training_mode(False)
    with torch.no_grad():
        predicted = policy.get_distribution(observations).get_actions(deterministic=True)
    return float((predicted == actions).all(dim=1).float().mean())
