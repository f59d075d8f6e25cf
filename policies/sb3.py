"""Stable-Baselines3 with parameter sharing: one policy acts for every CAV, each agent of each environment
copy being one of the vector environment's slots (SuperSuit's ``pettingzoo_env_to_vec_env_v1`` and
``concat_vec_envs_v1``).

SuperSuit 3.11 and SB3 2.9 do not work together out of the box; the thin layers here mend it:

- :class:`PaddedAgents` keeps every possible agent in the game: an agent that has left (a CAV leaving a
  replayed scene) gets zero observations and rewards and stays terminated, and the episode ends when every
  agent is done (SuperSuit's ``black_death_v3`` combines the flags with AND instead of OR);
- :class:`SB3VecEnv` is the SB3 side of SuperSuit's vector env: ``seed()`` works (``PPO(seed=...)``) and
  gives every copy its own seed (SuperSuit's copies are clones with one random state), actions are cast
  to the action space's dtype (MultiDiscrete and MultiBinary otherwise fail to concatenate), and time-limit
  truncation is reported as such (``TimeLimit.truncated``), so that SB3 bootstraps instead of treating it as
  termination.

    vec_env = make_vec_env(n_envs=2, detector="oracle")          # processes=2: the copies step on two cores
    model = train("ppo", total_timesteps=20_000, env_config={"detector": "oracle"}, log_dir="runs/ppo")
    policy = SB3Policy(model)            # acts in the PettingZoo env: policy.act(observation)
    save_policy(model, "ppo.pt", env_config); load_policy("ppo.pt")   # plain tensors, no pickle
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import supersuit as ss
from gymnasium import spaces
from pettingzoo import ParallelEnv
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.vec_env import VecEnv
from supersuit.vector import ConcatVecEnv

from coopenv.backends import DEFAULT_DETECTOR, make_backend
from coopenv.comm import DEFAULT_SPARSE, MAX_LEVELS, MessageLevels
from coopenv.config import MAX_BEV_SIZE
from coopenv.coop_perception import CoopPerceptionEnv
from coopenv.episode_cache import EpisodeCache
from perception.utils.io import atomic_write

__all__ = ["PaddedAgents", "SB3VecEnv", "shared_env_config", "make_vec_env", "train", "save_policy", "save_weights",
           "load_policy", "SB3Policy", "ALGORITHMS", "MAX_POLICY_BYTES", "PolicyMismatchError"]


class PaddedAgents(ParallelEnv):
    """Every possible agent, always: agents that are absent or gone get zero observations, zero rewards and
    stay terminated; the episode is over when every agent is terminated or truncated."""

    def __init__(self, env: ParallelEnv, seed_offset: int = 0):
        self.env = env
        self.seed_offset = seed_offset  # added to every reset seed (each copy its own seed across processes)
        self.metadata = env.metadata
        self.possible_agents = list(env.possible_agents)
        self.render_mode = getattr(env, "render_mode", None)
        self.agents: list[str] = []
        self._gone: set[str] = set()

    @property
    def unwrapped(self):
        return self.env.unwrapped

    def observation_space(self, agent):
        return self.env.observation_space(agent)

    def action_space(self, agent):
        return self.env.action_space(agent)

    def _zeros(self, agent):
        space = self.observation_space(agent)
        if isinstance(space, spaces.Dict):
            return {k: np.zeros(s.shape, s.dtype) for k, s in space.spaces.items()}
        return np.zeros(space.shape, space.dtype)

    def reset(self, seed=None, options=None):
        observations, infos = self.env.reset(seed=None if seed is None else seed + self.seed_offset, options=options)
        self.agents = list(self.possible_agents)
        self._gone = set(self.possible_agents) - set(self.env.agents)
        return ({a: observations.get(a, self._zeros(a)) for a in self.agents},
                {a: infos.get(a, {}) for a in self.agents})

    def step(self, actions):
        live = {a: actions[a] for a in self.env.agents}
        observations, rewards, terminations, truncations, infos = self.env.step(live)
        out = ({}, {}, {}, {}, {})
        for a in self.possible_agents:
            if a in observations:
                values = (observations[a], rewards[a], terminations[a], truncations[a], infos[a])
                if terminations[a]:
                    self._gone.add(a)
            else:
                values = (self._zeros(a), 0.0, True, False, {})
            for store, value in zip(out, values, strict=True):
                store[a] = value
        if not self.env.agents:  # every agent done: the episode is over for all
            self.agents = []
        return out

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()


class SB3VecEnv(VecEnv):
    """SuperSuit's concatenated vector env (the gymnasium-style one) as an SB3 ``VecEnv``."""

    def __init__(self, venv):
        super().__init__(venv.num_envs, venv.observation_space, venv.action_space)
        self.venv = venv
        self.render_mode = getattr(venv, "render_mode", None)
        self._actions = None

    def reset(self):
        seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
        observations, infos = self.venv.reset(seed=seed)  # copy k is reset with seed + k
        self._reset_seeds()
        self.reset_infos = list(infos)
        return observations

    def step_async(self, actions) -> None:
        self._actions = np.asarray(actions).astype(self.action_space.dtype, copy=False)

    def step_wait(self):
        observations, rewards, terminations, truncations, infos = self.venv.step(self._actions)
        terminations, truncations = np.asarray(terminations, bool), np.asarray(truncations, bool)
        infos = [dict(info) for info in infos]
        for k, info in enumerate(infos):
            info["TimeLimit.truncated"] = bool(truncations[k] and not terminations[k])
        return observations, np.asarray(rewards, np.float32), terminations | truncations, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name, None)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list[Any]:
        raise AttributeError(f"{method_name}: the agents of a parameter-sharing vector env share one environment")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)

    def render(self, mode: str | None = None):
        return self.venv.render()


def shared_env_config(env_config: Mapping) -> dict:
    """``env_config`` with what copies of the environment in one process share built once: the detector (a name or
    path loaded) and the episode cache (``cache=N`` episodes in all)."""
    shared = dict(env_config)
    shared["detector"] = make_backend(shared.pop("detector", DEFAULT_DETECTOR), device=shared.get("device"))
    if isinstance(shared.get("cache"), int) and shared["cache"]:
        shared["cache"] = EpisodeCache(shared["cache"])
    return shared


def make_vec_env(n_envs: int = 1, env_configs: Sequence[Mapping] | None = None, processes: int = 1,
                 **env_config) -> SB3VecEnv:
    """``n_envs`` copies of the environment, every agent a slot of one SB3 vector env (parameter sharing).
    With ``env_configs``, copy k uses ``{**env_config, **env_configs[k % len(env_configs)]}`` (e.g. one
    budget per copy, so that one policy learns them all). A detector given as a name or path is loaded once
    and shared by the copies, and so is the episode cache (``cache=N`` episodes in all). ``processes`` > 1
    steps the copies in that many worker processes (SuperSuit's ``ProcConcatVec``), contiguous groups of
    copies each, every process with its own detector, episode cache (``cache=N`` each) and fusion memo, and
    the torch thread count of this one; copy k is seeded as in one process."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if not 1 <= processes <= n_envs:
        raise ValueError(f"processes must be from 1 to n_envs ({n_envs}), got {processes}")
    variants = [dict(c) for c in (env_configs or [{}])]
    if processes > 1:
        return _in_processes(n_envs, variants, processes, env_config)
    vecs = _Copies(env_config, variants, range(n_envs)).vector_envs()
    if n_envs == 1:
        return SB3VecEnv(vecs[0])
    # SuperSuit's concatenation (what concat_vec_envs_v1 builds, without its deep copies of one env: each copy
    # has its own config and they share the detector).
    return SB3VecEnv(ConcatVecEnv([lambda v=v: v for v in vecs]))


class _Copies:
    """Copies ``copies`` of the environment (their configs from ``env_config`` and ``variants``), sharing one
    detector and episode cache; a picklable recipe, so that worker process ``worker`` builds its own."""

    def __init__(self, env_config: Mapping, variants: list[dict], copies: Sequence[int], threads: int | None = None,
                 worker: int = 0):
        self.env_config, self.variants, self.copies = dict(env_config), variants, list(copies)
        self.threads, self.worker = threads, worker

    def vector_envs(self, seed_offset: int = 0) -> list:
        shared = shared_env_config(self.env_config)
        return [ss.pettingzoo_env_to_vec_env_v1(PaddedAgents(
            CoopPerceptionEnv(**{**shared, **self.variants[k % len(self.variants)]}), seed_offset))
            for k in self.copies]

    def __call__(self, *_):
        """In a worker process: the copies concatenated. SuperSuit seeds worker p's j-th copy with seed + p + j;
        the offset s - p (s: the worker's first copy) makes that seed + s + j, as in one process."""
        import torch

        if self.threads is not None:
            torch.set_num_threads(self.threads)
        vecs = self.vector_envs(seed_offset=self.copies[0] - self.worker)
        return ConcatVecEnv([lambda v=v: v for v in vecs])


def _in_processes(n_envs: int, variants: list[dict], processes: int, env_config: Mapping) -> SB3VecEnv:
    """The copies in ``processes`` workers, contiguous groups as even as can be."""
    import torch
    from supersuit.vector.multiproc_vec import ProcConcatVec

    bounds = [n_envs * p // processes for p in range(processes + 1)]
    recipes = [_Copies(env_config, variants, range(bounds[p], bounds[p + 1]), threads=torch.get_num_threads(),
                       worker=p) for p in range(processes)]
    # The spaces, from a copy without detector or cache (they depend on neither).
    example = PaddedAgents(CoopPerceptionEnv(**{**dict(env_config), **variants[0], "detector": "oracle", "cache": 0}))
    agent = example.possible_agents[0]
    venv = ProcConcatVec(recipes, example.observation_space(agent), example.action_space(agent),
                         n_envs * len(example.possible_agents), example.metadata)
    return SB3VecEnv(venv)


def _algorithms():
    from stable_baselines3 import A2C, PPO

    return {"ppo": PPO, "a2c": A2C}


ALGORITHMS = ("ppo", "a2c")


def train(algo: str = "ppo", total_timesteps: int = 100_000, env_config: Mapping | None = None, n_envs: int = 1,
          seed: int = 0, log_dir: str | os.PathLike | None = None, checkpoint_every: int = 0,
          eval_every: int = 0, eval_episodes: int = 3, progress_bar: bool = True, algo_kwargs: Mapping | None = None,
          save_path: str | os.PathLike | None = None, env_configs: Sequence[Mapping] | None = None,
          init: SB3Policy | None = None, processes: int = 1, imitate=None, imitate_seeds=None):
    """Train one shared policy for every CAV (``env_configs``: per-copy overrides, see :func:`make_vec_env`).
    TensorBoard logs and checkpoints (every ``checkpoint_every`` steps) go to ``log_dir``; ``eval_every``
    steps, an evaluation on separate episodes keeps the best model there. Dict observations get
    ``MultiInputPolicy``. ``init``: a loaded policy (:func:`load_policy`) to start from, whose spaces must be the
    environment's (fine-tuning; its network's shape is kept). ``processes``: worker processes the copies step
    in (:func:`make_vec_env`). ``imitate``: a baseline policy whose actions the network is cloned from before PPO
    starts (:mod:`policies.imitation`), on the episodes of ``imitate_seeds`` (default: the training pool,
    ``episode_seeds``) in every copy's configuration; ``model.imitation_match`` is then the share of those
    agent-steps it acts on as the baseline does. Returns the model (also saved to ``save_path``)."""
    from stable_baselines3.common.callbacks import EvalCallback

    algorithms = _algorithms()
    if algo not in ALGORITHMS:
        raise ValueError(f"algo must be one of {ALGORITHMS}, got {algo!r}")
    env_config = dict(env_config or {})
    if imitate is not None and init is not None:
        raise ValueError("give init (a trained policy to start from) or imitate (a baseline to clone), not both")
    if imitate is not None and processes == 1:
        # One detector and episode cache for the clone's episodes and the copies: the scenes it rolls are the ones
        # training reads, so they are rolled once.
        env_config = shared_env_config(env_config)
    env = make_vec_env(n_envs, env_configs, processes, **env_config)
    policy = "MultiInputPolicy" if isinstance(env.observation_space, spaces.Dict) else "MlpPolicy"
    tensorboard = None
    callbacks = []
    if log_dir is not None:
        log_dir = Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        tensorboard = str(log_dir / "tensorboard")
        if checkpoint_every:
            callbacks.append(_AtomicCheckpoints(max(checkpoint_every // env.num_envs, 1), str(log_dir / "checkpoints"),
                                                name_prefix=algo))
        if eval_every:
            evaluation = make_vec_env(1, env_configs, **{**env_config, "cache": 0, "episode_seeds": None})
            evaluation.seed(seed + 10_000)
            callbacks.append(EvalCallback(evaluation, n_eval_episodes=eval_episodes * evaluation.num_envs,
                                          eval_freq=max(eval_every // env.num_envs, 1),
                                          best_model_save_path=str(log_dir / "best"), log_path=str(log_dir / "eval"),
                                          deterministic=True, verbose=0))
    algo_kwargs = dict(algo_kwargs or {})
    if init is not None:
        start = init.model
        if start.observation_space != env.observation_space or start.action_space != env.action_space:
            raise ValueError(f"init: the policy was trained for observations {start.observation_space} and actions "
                             f"{start.action_space}, this environment has {env.observation_space} and "
                             f"{env.action_space}")
        for variant in env_configs or [{}]:
            init.check_config({**env_config, **variant})
        algo_kwargs["policy_kwargs"] = {**algo_kwargs.get("policy_kwargs", {}), "net_arch": _net_arch(start)}
    model = algorithms[algo](policy, env, seed=seed, tensorboard_log=tensorboard, verbose=0, **algo_kwargs)
    if init is not None:
        model.policy.load_state_dict(init.model.state_dict())
    if imitate is not None:
        from policies.imitation import clone, demonstrations

        seeds = imitate_seeds if imitate_seeds is not None else range(env_config.get("episode_seeds") or 8)
        demos = demonstrations(imitate, shared_env_config(env_config), env_configs, seeds, gamma=model.gamma)
        model.imitation_match = clone(model.policy, demos, seed=seed)
    model.learn(total_timesteps=total_timesteps, callback=callbacks or None, progress_bar=progress_bar)
    if save_path is not None:
        atomic_write(save_path, model.save)
    env.close()
    return model


class _AtomicCheckpoints(CheckpointCallback):
    """SB3's ``CheckpointCallback`` writing each checkpoint atomically (a temp file in the same folder, then a
    rename): a run killed mid-write leaves the earlier checkpoints and no empty or truncated zip."""

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            atomic_write(self._checkpoint_path(extension="zip"), self.model.save)
        return True


POLICY_FORMAT = "coopenv-policy/4"
# Earlier formats, for the error that says why such a file does not load.
_RETIRED_FORMATS = {"coopenv-policy/1": "four request levels and the observation layout before channel conditions",
                    "coopenv-policy/2": "the observation layout before each slot's link delay",
                    "coopenv-policy/3": "the observation layout before the shared medium's queues and load, and each "
                                        "slot's map age and time in range"}
# Bounds on what a policy file may describe, checked before any space or network is built from it.
MAX_POLICY_BYTES = 64 << 20  # the file on disk and its zip entries inflated; the shipped policy has 82 kB
MAX_PARTNERS = 256  # partner slots (a scene's CAVs but one)
_MAX_LAYERS = 16  # hidden layers of each of net_arch's pi and vf
_DESCRIPTION = ("partners", "levels", "action_mode", "observation", "bev_size", "net_arch", "state_dict")


def _spaces(meta: Mapping) -> tuple[spaces.Space, spaces.Space]:
    """The observation and action spaces a saved policy was trained for, rebuilt from its description."""
    from coopenv.observation import bev_space, flat_space

    vector = flat_space(meta["partners"])
    observation = spaces.Dict({"vector": vector, "bev": bev_space(meta["bev_size"])}) \
        if meta["observation"] == "dict" else vector
    action = spaces.MultiBinary(meta["partners"]) if meta["action_mode"] == "whom" else \
        spaces.MultiDiscrete([MessageLevels(tuple(meta["levels"])).count] * meta["partners"])
    return observation, action


def save_policy(model, path: str | os.PathLike, env: CoopPerceptionEnv | Mapping, **extra) -> None:
    """The model's policy network as plain tensors plus a description of its spaces (no pickled objects), so
    that :func:`load_policy` reads it with ``torch.load(weights_only=True)``. ``env``: the environment (or
    its config) it acts in. Written atomically."""
    config = env if isinstance(env, Mapping) else {"partners": env.partners, "action_mode": env.action_mode,
                                                    "observation": env.observation_mode, "bev_size": env.bev_size,
                                                    "levels": env.levels.sparse}
    save_weights(path, config, model.policy.state_dict(), _net_arch(model.policy), **extra)


def save_weights(path: str | os.PathLike, config: Mapping, state_dict: Mapping, net_arch: Mapping, **extra) -> None:
    """Write an SB3 ``ActorCriticPolicy``'s ``state_dict`` of ``net_arch`` as a policy file for the environment of
    ``config`` (the body of :func:`save_policy`, and the format other engines convert their weights to)."""
    import torch

    partners = config.get("partners")
    if partners is None:
        partners = CoopPerceptionEnv(**config).partners
    levels = [float(f) for f in MessageLevels(config.get("levels", DEFAULT_SPARSE)).sparse]
    meta = {"format": POLICY_FORMAT, "partners": int(partners), "levels": levels,
            "action_mode": config.get("action_mode", "levels"),
            "observation": config.get("observation", "flat"), "bev_size": int(config.get("bev_size", 32)),
            "net_arch": {key: list(widths) for key, widths in net_arch.items()}, "extra": extra}
    atomic_write(Path(path), lambda handle: torch.save({**meta, "state_dict": state_dict}, handle))


def _net_arch(policy) -> dict:
    arch = policy.net_arch
    return dict(arch) if isinstance(arch, dict) else {"pi": list(arch), "vf": list(arch)}


def load_policy(path: str | os.PathLike, device: str = "cpu") -> SB3Policy:
    """A policy saved by :func:`save_policy`, ready to act in the PettingZoo or Gymnasium environment; ``ValueError``
    naming the file and the problem if it is not one (checked before anything is built from it)."""
    from stable_baselines3.common.policies import ActorCriticPolicy, MultiInputActorCriticPolicy

    from perception.models.checkpoint import load_plain

    saved = load_plain(path, "policy file", map_location=device, max_bytes=MAX_POLICY_BYTES)
    version = saved.get("format") if isinstance(saved, dict) else None
    if version in _RETIRED_FORMATS:
        raise ValueError(f"{path}: a policy for {_RETIRED_FORMATS[version]} ({version}); retrain it with "
                         "`coopenv train-policy`")
    if not isinstance(version, str) or version != POLICY_FORMAT:
        raise ValueError(f"{path}: not a valid policy file for this project (format {POLICY_FORMAT!r} expected)")
    _check_description(saved, path)
    observation, action = _spaces(saved)
    _check_weight_count(saved, observation, path)
    cls = MultiInputActorCriticPolicy if isinstance(observation, spaces.Dict) else ActorCriticPolicy
    policy = cls(observation, action, lr_schedule=lambda _: 0.0, net_arch=saved["net_arch"]).to(device)
    try:
        policy.load_state_dict(saved["state_dict"])
    except (RuntimeError, TypeError, ValueError) as error:
        raise ValueError(f"{path}: weights do not fit the described policy: {error}") from error
    policy.set_training_mode(False)
    description = {key: saved[key] for key in ("partners", "action_mode", "observation", "bev_size")}
    description["levels"] = MessageLevels(tuple(saved["levels"])).sparse
    return SB3Policy(policy, name=saved.get("extra", {}).get("name", "ppo"), path=path, description=description)


class PolicyMismatchError(ValueError):
    """A policy file used in an environment other than the one it was trained for (other request levels, action
    mode, partner slots or observation): its actions would mean other messages there."""


def _invalid(path, problem: str) -> ValueError:
    """The error for a policy file that is not one, naming the file and the problem."""
    return ValueError(f"{path}: not a valid policy file for this project: {problem}")


def _is_int(value, low: int, high: int) -> bool:
    """Whether ``value`` is an int (not a bool) from ``low`` to ``high``."""
    return not isinstance(value, bool) and isinstance(value, int) and low <= value <= high


def _check_description(saved: dict, path) -> None:
    """Check each entry of a loaded policy file (types, ranges) before spaces and networks are built from it:
    a file could otherwise describe millions of partners and take minutes and gigabytes to refuse."""
    import torch

    missing = [key for key in _DESCRIPTION if key not in saved]
    if missing:
        raise _invalid(path, f"it lacks {', '.join(missing)}")
    for key, high in (("partners", MAX_PARTNERS), ("bev_size", MAX_BEV_SIZE)):
        if not _is_int(saved[key], 1, high):
            raise _invalid(path, f"{key} must be an integer from 1 to {high}, got {saved[key]!r}")
    for key, known in (("action_mode", ("levels", "whom")), ("observation", ("flat", "dict"))):
        if not isinstance(saved[key], str) or saved[key] not in known:
            raise _invalid(path, f"{key} must be one of {', '.join(known)}, got {saved[key]!r}")
    levels = saved["levels"]
    if not isinstance(levels, list | tuple) or len(levels) > MAX_LEVELS \
            or not all(isinstance(f, float | int) and not isinstance(f, bool) for f in levels):
        raise _invalid(path, f"levels must be a list of sparse cell fractions, got {levels!r}")
    try:
        MessageLevels(tuple(levels))
    except ValueError as error:
        raise _invalid(path, str(error)) from None
    arch = _arch(saved["net_arch"])
    if not isinstance(arch, dict) or set(arch) != {"pi", "vf"} or not all(
            isinstance(layers, list) and len(layers) <= _MAX_LAYERS and all(_is_int(w, 1, 1 << 20) for w in layers)
            for layers in arch.values()):
        raise _invalid(path, f"net_arch must be {{'pi': [widths], 'vf': [widths]}} (or one list for both) with at "
                             f"most {_MAX_LAYERS} positive widths each, got {saved['net_arch']!r}")
    state = saved["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise _invalid(path, "state_dict must map parameter names to tensors")
    for name, tensor in state.items():
        if tensor.is_floating_point() and tensor.numel() and not bool(tensor.isfinite().all()):
            raise _invalid(path, f"weight {name!r} holds NaN or infinite values")
    extra = saved.get("extra", {})
    if not isinstance(extra, dict) or not isinstance(extra.get("name", "ppo"), str):
        raise _invalid(path, "extra must be a mapping whose 'name' is a string")


def _arch(net_arch):
    """``net_arch`` as SB3 reads it: one list of widths means the same layers for pi and vf."""
    return {"pi": net_arch, "vf": net_arch} if isinstance(net_arch, list) else net_arch


def _check_weight_count(saved: dict, observation: spaces.Space, path) -> None:
    """Refuse a description whose first hidden layers alone need more weights than the file stores, before
    the network is allocated (its weights could not fit anyway)."""
    inputs = spaces.flatdim(observation)
    described = sum(fan_in * width for layers in _arch(saved["net_arch"]).values()
                    for fan_in, width in zip([inputs, *layers[:-1]], layers, strict=True))
    stored = sum(tensor.numel() for tensor in saved["state_dict"].values())
    if described > stored:
        raise _invalid(path, f"its net_arch needs at least {described} weights for {inputs} inputs, the file stores "
                             f"{stored}")


def _description(env) -> dict:
    """What a policy file records of the environment ``env`` (a :class:`CoopPerceptionEnv`) it acts in."""
    return {"partners": env.partners, "levels": tuple(env.levels.sparse), "action_mode": env.action_mode,
            "observation": env.observation_mode, "bev_size": env.bev_size}


class SB3Policy:
    """An SB3 model or policy network acting for one agent at a time: ``act(observation) -> action``
    (deterministic). Loaded from a file, it keeps the file's ``path`` and the ``description`` of the environment it
    was trained for, which :meth:`check_env` compares with the environment it is used in."""

    def __init__(self, model, name: str = "ppo", path: str | os.PathLike | None = None,
                 description: Mapping | None = None):
        self.model, self.name, self.path = model, name, path
        self.description = dict(description) if description is not None else None

    def check_env(self, env) -> None:
        """Raise :class:`PolicyMismatchError`, naming the file and each difference (levels, action mode, partners,
        observation), unless ``env`` is an environment this policy was trained for; before it acts there."""
        if self.description is None:
            agent = env.possible_agents[0]
            if self.model.observation_space != env.observation_space(agent) \
                    or self.model.action_space != env.action_space(agent):
                raise PolicyMismatchError(f"policy {self.name!r} was trained for observations "
                                          f"{self.model.observation_space} and actions {self.model.action_space}; "
                                          f"this environment has {env.observation_space(agent)} and "
                                          f"{env.action_space(agent)}")
            return
        self._compare(_description(env))

    def check_config(self, config: Mapping) -> None:
        """:meth:`check_env` for an environment config's request levels and action mode (the parts its spaces do
        not show), e.g. a training run started from this policy."""
        if self.description is not None:
            levels = MessageLevels(tuple(config.get("levels", DEFAULT_SPARSE))).sparse
            self._compare({"levels": levels, "action_mode": config.get("action_mode", "levels")})

    def _compare(self, current: Mapping) -> None:
        """Raise :class:`PolicyMismatchError` for every entry of ``current`` that differs from the description."""
        differences = [f"{key} {_shown(self.description[key])} vs {_shown(value)}" for key, value in current.items()
                       if not (key == "bev_size" and self.description["observation"] != "dict")
                       and _shown(self.description[key]) != _shown(value)]
        if differences:
            raise PolicyMismatchError(f"{self.path}: the policy was trained for another environment; its file vs "
                                      f"this environment: {'; '.join(differences)} (its actions would mean other "
                                      "messages here)")

    def act(self, observation):
        """The deterministic action for one agent's ``observation``."""
        action, _ = self.model.predict(observation, deterministic=True)
        return action

    def __call__(self, observation, action_space=None):
        return self.act(observation)


def _shown(value) -> str:
    """``value`` as a difference shows it: a sequence of fractions as a tuple of floats."""
    return str(tuple(float(f) for f in value)) if isinstance(value, list | tuple) else str(value)
