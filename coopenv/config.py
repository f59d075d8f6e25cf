"""The environment's settings, grouped by the stage that reads them and validated here, in one place.

:class:`~coopenv.coop_perception.CoopPerceptionEnv` takes them as flat keyword arguments (the PettingZoo
convention) and builds an :class:`EnvConfig` from them: ``scene`` (where frames come from), ``detector``
(which one, on which device), ``agents`` (spaces), ``channel`` (budgets and message sizes), ``scoring``
(quality) and ``reward``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coopenv.comm import FRAME_RATE, MessageLevels, budget_bytes
from coopenv.conditions import Conditions, make_conditions
from coopenv.rewards import QUALITIES, Reward
from perception._validate import flag, integer, non_negative_number

__all__ = ["SceneConfig", "DetectorChoice", "AgentConfig", "ChannelConfig", "ScoringConfig", "EnvConfig",
           "RENDER_MODES"]

RENDER_MODES = ("rgb_array", "human")


@dataclass(frozen=True)
class SceneConfig:
    """Live highway-env traffic (``scenario``, ``n_cavs`` LiDAR vehicles, ``lidar``) or a recording
    (``data_dir``); episodes of at most ``max_cycles`` frames, drawn from ``range(episode_seeds)`` when set."""

    scenario: str = "intersection"
    n_cavs: int = 4
    data_dir: str | None = None
    lidar: object = "32"
    max_cycles: int = 100
    communication_range: float = 70.0
    episode_seeds: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "max_cycles", integer(self.max_cycles, "max_cycles", 1))
        if non_negative_number(self.communication_range, "communication_range") == 0:
            raise ValueError("communication_range must be positive, got 0")
        object.__setattr__(self, "communication_range", float(self.communication_range))
        if self.episode_seeds is not None and (not isinstance(self.episode_seeds, int | np.integer)
                                               or self.episode_seeds < 1):
            raise ValueError(f"episode_seeds must be a positive integer or None, got {self.episode_seeds!r}")


@dataclass(frozen=True)
class DetectorChoice:
    """``detector``: "oracle", a shipped name, a checkpoint path, a CooperativeDetector or a ready backend
    (:func:`coopenv.backends.make_backend` resolves it), on ``device`` (None: where it is, or the CPU)."""

    detector: object = "lite-sada-gate"
    device: str | None = None


@dataclass(frozen=True)
class AgentConfig:
    """What an agent sees and does: ``partners`` slots (None: every other CAV), ``action_mode`` "levels"
    (nothing / boxes / sparse / full per slot) or "whom" (full map or nothing), ``observation`` "flat" or
    "dict" (adds a ``bev_size`` raster)."""

    partners: int | None = None
    action_mode: str = "levels"
    observation: str = "flat"
    bev_size: int = 32

    def __post_init__(self):
        if self.action_mode not in ("levels", "whom"):
            raise ValueError(f"action_mode must be 'levels' or 'whom', got {self.action_mode!r}")
        if self.observation not in ("flat", "dict"):
            raise ValueError(f"observation must be 'flat' or 'dict', got {self.observation!r}")
        object.__setattr__(self, "bev_size", integer(self.bev_size, "bev_size", 1))


@dataclass(frozen=True)
class ChannelConfig:
    """The links: ``budget`` in bytes per frame (from a link preset or a number), per receiver or for all
    at once (``shared_channel``); the request ``levels`` (:class:`~coopenv.comm.MessageLevels`: the sparse
    sizes between boxes and the full map), ``bytes_per_value`` each; ``conditions``
    (:mod:`coopenv.conditions`): localisation noise, latency and loss."""

    budget: int
    shared_channel: bool = False
    levels: MessageLevels = MessageLevels()
    bytes_per_value: int = 2
    conditions: Conditions = Conditions("ideal")

    def __post_init__(self):
        object.__setattr__(self, "shared_channel", flag(self.shared_channel, "shared_channel"))
        if not isinstance(self.levels, MessageLevels):
            object.__setattr__(self, "levels", MessageLevels(self.levels))

    @property
    def link_rate(self) -> float:
        """Bits per second the budget stands for (its bytes per frame at the frame rate)."""
        return self.budget * 8.0 * FRAME_RATE


@dataclass(frozen=True)
class ScoringConfig:
    """How detections are scored: ``quality`` at ``iou_threshold``, counting the detections scored at
    least ``score_threshold`` (F1, recall, precision; AP ranks them all)."""

    quality: str = "f1"
    iou_threshold: float = 0.5
    score_threshold: float = 0.5

    def __post_init__(self):
        if self.quality not in QUALITIES:
            raise ValueError(f"quality must be one of {QUALITIES}, got {self.quality!r}")
        object.__setattr__(self, "iou_threshold", float(self.iou_threshold))
        if not 0.0 <= float(self.score_threshold) < 1.0:
            raise ValueError(f"score_threshold must be in [0, 1), got {self.score_threshold!r}")
        object.__setattr__(self, "score_threshold", float(self.score_threshold))


@dataclass(frozen=True)
class EnvConfig:
    """Every setting of one environment, by stage."""

    scene: SceneConfig
    detector: DetectorChoice
    agents: AgentConfig
    channel: ChannelConfig
    scoring: ScoringConfig
    reward: Reward
    render_mode: str | None = None

    def __post_init__(self):
        if self.render_mode not in (None, *RENDER_MODES):
            raise ValueError(f"render_mode must be one of {list(RENDER_MODES)} or None, got {self.render_mode!r}")
        if not isinstance(self.reward, Reward):
            raise ValueError(f"reward must be a coopenv.rewards.Reward, got {type(self.reward).__name__}")

    @classmethod
    def from_keywords(cls, *, scenario, n_cavs, data_dir, lidar, max_cycles, communication_range, episode_seeds,
                      detector, device, partners, action_mode, observation, bev_size, budget, shared_channel,
                      levels, bytes_per_value, conditions, pose_noise, latency, loss, quality,
                      iou_threshold, score_threshold, cost_weight, drop_penalty, team_reward, reward,
                      render_mode) -> EnvConfig:
        """The groups from the environment's flat keywords (``reward`` None: the default :class:`Reward`
        from ``cost_weight``, ``drop_penalty`` and ``team_reward``)."""
        agents = AgentConfig(partners, action_mode, observation, bev_size)
        scoring = ScoringConfig(quality, iou_threshold, score_threshold)
        scene = SceneConfig(scenario, n_cavs, data_dir, lidar, max_cycles, communication_range, episode_seeds)
        channel = ChannelConfig(budget_bytes(budget), shared_channel, levels, bytes_per_value,
                                make_conditions(conditions, pose_noise, latency, loss))
        if reward is None:
            reward = Reward(cost_weight, drop_penalty, team_reward)
        return cls(scene, DetectorChoice(detector, device), agents, channel, scoring, reward, render_mode)
