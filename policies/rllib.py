"""RLlib PPO with parameter sharing: every CAV is mapped to one RLModule, trained from env runners that Ray places
on this machine or on a running cluster (:mod:`coopenv.cluster`), and saved in the project's policy format.

The module is configured as SB3's PPO policy (separate actor and critic MLPs of :data:`NET_ARCH`, tanh, linear
heads), so its weights, renamed by :func:`sb3_state_dict`, load with :func:`policies.sb3.load_policy` and act and
evaluate like an SB3-trained policy. PPO's settings follow SB3's defaults too. Each env runner's environment
copies are the PettingZoo env wrapped by RLlib's own ``ParallelPettingZooEnv`` (it passes RLlib's env check
with PettingZoo 1.28; an agent that leaves a replay is terminated, as RLlib expects).

    config = {"detector": "oracle", "max_cycles": 20}
    state_dict = train(2000, config, num_env_runners=2)             # Ray on this machine, two env runners
    save_weights("policy.pt", config, state_dict, NET_ARCH)         # then load_pretrained_policy("policy.pt")
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from coopenv.cluster import ray_session, require_ray
from coopenv.coop_perception import CoopPerceptionEnv
from policies.sb3 import shared_env_config

__all__ = ["MODULE", "NET_ARCH", "RLLIB", "EnvCopies", "ppo_config", "train", "sb3_state_dict"]

MODULE = "shared"  # the one RLModule every agent is mapped to
NET_ARCH = {"pi": [64, 64], "vf": [64, 64]}  # SB3's default for PPO's MlpPolicy
RLLIB = "coopenv train-policy --engine rllib"  # what needs RLlib, as its error names it
ENV = "coopenv-coop-perception"  # the name the env creator is registered under with Ray
# SB3's PPO defaults where RLlib's differ, so that both engines run the same algorithm.
_SB3_PPO = {"clip_param": 0.2, "lambda_": 0.95, "vf_loss_coeff": 0.5, "grad_clip": 0.5, "grad_clip_by": "global_norm",
            "use_kl_loss": False, "num_epochs": 10}
_CONSTANTS = ("pi.log_std_clip_param_const", "vf.log_std_clip_param_const")  # RLlib's heads' constants: no weights


class EnvCopies:
    """The env creator of every env runner: its ``copies`` environments, copy ``k`` of all runners taking
    ``env_configs[k % len(env_configs)]`` over ``env_config`` (as :func:`policies.sb3.make_vec_env`'s copies do), the
    copies of one runner sharing its detector and episode cache; each an RLlib ``ParallelPettingZooEnv``."""

    def __init__(self, env_config: Mapping, env_configs: Sequence[Mapping] | None = None, copies: int = 1):
        self.env_config = dict(env_config)
        self.variants = [dict(c) for c in (env_configs or [{}])]
        self.copies = copies
        self._shared: dict | None = None
        self._made = 0

    def __call__(self, context):
        from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

        if self._shared is None:
            self._shared = shared_env_config(self.env_config)
        k = max(context.worker_index - 1, 0) * self.copies + self._made  # worker 0: sampling in this process
        self._made += 1
        return ParallelPettingZooEnv(CoopPerceptionEnv(**{**self._shared, **self.variants[k % len(self.variants)]}))


def _to_shared_module(agent_id, episode, **kwargs) -> str:
    """RLlib's policy mapping: every agent acts with the one module."""
    return MODULE


def ppo_config(env_config: Mapping, env_configs: Sequence[Mapping] | None = None, num_env_runners: int = 1,
               copies: int = 1, seed: int = 0, n_steps: int = 128, batch_size: int = 256, gamma: float = 0.99,
               learning_rate: float = 3e-4, ent_coef: float = 0.0):
    """RLlib's ``PPOConfig`` of one module for every CAV over ``num_env_runners`` env runners (0: sampling in this
    process) of ``copies`` environments each; an update every ``n_steps`` steps of every agent of every copy (SB3's
    rollout), in minibatches of ``batch_size`` agent steps. Registers the env creator with Ray."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.tune.registry import register_env

    register_env(ENV, EnvCopies(env_config, env_configs, copies))
    model = DefaultModelConfig(fcnet_hiddens=list(NET_ARCH["pi"]), fcnet_activation="tanh", vf_share_layers=False)
    batch = n_steps * max(num_env_runners, 1) * copies  # env steps (RLlib's count), of every agent each
    return (PPOConfig()
            .environment(ENV)
            .env_runners(num_env_runners=num_env_runners, num_envs_per_env_runner=copies)
            .multi_agent(policies={MODULE}, policy_mapping_fn=_to_shared_module)
            .training(train_batch_size_per_learner=batch, minibatch_size=min(batch_size, batch), gamma=gamma,
                      lr=learning_rate, entropy_coeff=ent_coef, **_SB3_PPO)
            .rl_module(model_config=model)
            .debugging(seed=seed))


def sb3_state_dict(module_state: Mapping) -> dict[str, torch.Tensor]:
    """The weights of the PPO module of :func:`ppo_config` under the names of SB3's ``ActorCriticPolicy`` of
    :data:`NET_ARCH`, the same network; ``ValueError`` if RLlib's layout is not the one expected (another Ray)."""
    names = {"pi.net.mlp.0": "action_net", "vf.net.mlp.0": "value_net"}
    for i in range(len(NET_ARCH["pi"])):  # Linear, Tanh, Linear, Tanh: the weights at even positions in both
        names[f"encoder.actor_encoder.net.mlp.{2 * i}"] = f"mlp_extractor.policy_net.{2 * i}"
        names[f"encoder.critic_encoder.net.mlp.{2 * i}"] = f"mlp_extractor.value_net.{2 * i}"
    wanted = {f"{layer}.{part}" for layer in names for part in ("weight", "bias")}
    if set(module_state) - set(_CONSTANTS) != wanted:
        raise ValueError(f"RLlib's PPO module has weights {sorted(module_state)}; expected {sorted(wanted)} (the "
                         "module layout of the tested Ray 2.61)")
    return {f"{names[key.rsplit('.', 1)[0]]}.{key.rsplit('.', 1)[1]}":
            torch.as_tensor(module_state[key], dtype=torch.float32).detach().clone() for key in sorted(wanted)}


def train(total_timesteps: int, env_config: Mapping, env_configs: Sequence[Mapping] | None = None,
          num_env_runners: int = 1, copies: int = 1, seed: int = 0, address: str | None = None,
          log_dir: str | os.PathLike | None = None, progress: bool = True, **ppo) -> dict[str, torch.Tensor]:
    """Train one module for every CAV (see :func:`ppo_config`; ``ppo``: its PPO settings) until ``total_timesteps``
    agent steps (SB3's count), on Ray started here or the cluster at ``address``; returns the weights in SB3's
    layout (:func:`sb3_state_dict`). With ``log_dir``, TensorBoard curves under ``log_dir/tensorboard``."""
    from torch.utils.tensorboard import SummaryWriter

    require_ray(RLLIB, "rllib", "ray.rllib")
    with ray_session(address, RLLIB, "rllib") as ray:
        cpus = ray.cluster_resources().get("CPU", 0)
        if num_env_runners > cpus:
            raise ValueError(f"{num_env_runners} env runners need a CPU each and Ray has {cpus:.0f}: ask for fewer, or "
                             "add machines (ray start --address)")
        algo = ppo_config(env_config, env_configs, num_env_runners, copies, seed, **ppo).build_algo()
        writer = SummaryWriter(str(Path(log_dir) / "tensorboard" / "rllib_ppo")) if log_dir is not None else None
        start, steps = time.perf_counter(), 0
        try:
            while steps < total_timesteps:
                result = algo.train()["env_runners"]
                steps = int(sum(result["num_agent_steps_sampled_lifetime"].values()))
                returns = result.get("agent_episode_returns_mean", {})
                reward = float(np.mean(list(returns.values()))) if returns else float("nan")
                if writer is not None:
                    writer.add_scalar("rollout/ep_rew_mean", reward, steps)
                    writer.add_scalar("rollout/ep_len_mean", result.get("episode_len_mean", float("nan")), steps)
                if progress:
                    print(f"rllib ppo: {steps}/{total_timesteps} agent steps, return per agent {reward:.3f} "
                          f"({time.perf_counter() - start:.0f} s)", flush=True)
            weights = algo.learner_group.get_weights(module_ids=[MODULE])[MODULE]
        finally:
            algo.stop()
            if writer is not None:
                writer.close()
    return sb3_state_dict(weights)
