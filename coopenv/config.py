"""The environment's settings, grouped by the stage that reads them and validated here, in one place.

:class:`~coopenv.coop_perception.CoopPerceptionEnv` takes them as flat keyword arguments (the PettingZoo
convention). Each keyword is spelled once, as a field of one of the groups below; :meth:`EnvConfig.from_keywords`
routes every keyword to the group that has a field of its name, and :data:`KEYWORDS` (the environment's
signature) is read off the same fields. The groups: ``scene`` (where frames come from), ``detector`` (which one,
on which device), ``agents`` (spaces), ``channel`` (the link, messages and conditions), ``scoring`` (quality),
``rewarding`` (the reward) and ``memory`` (what is kept between steps and episodes).
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from types import MappingProxyType

import numpy as np

from coopenv.backends import DEFAULT_DETECTOR
from coopenv.comm import DEFAULT_SPARSE, Link, MessageLevels
from coopenv.conditions import Conditions, Latency, Loss, make_conditions
from coopenv.episode_cache import EpisodeCache
from coopenv.quality import QUALITIES
from coopenv.rewards import Reward
from perception.models.merging import LateMerge
from perception.utils.validation import flag, integer, non_negative_number, real_number

__all__ = ["SceneConfig", "DetectorChoice", "AgentConfig", "ChannelConfig", "ScoringConfig", "RewardConfig",
           "MemoryConfig", "EnvConfig", "KEYWORDS", "RENDER_MODES", "DEFAULT_FUSION_MEMO", "MAX_EPISODE_SEEDS",
           "MAX_BEV_SIZE", "MAX_BYTES_PER_VALUE", "MAX_CACHED_FRAMES", "MAX_MEMORY", "DEFAULT_MEMORY", "LATE_MERGES",
           "MAP_COMPENSATIONS"]

RENDER_MODES = ("rgb_array", "human")
# Receiver visits the fusion memo keeps by default: one request pattern of every receiver of 25 four-CAV episodes
# of 100 frames, or several of fewer (an entry is a few kB: the key and the fused boxes).
DEFAULT_FUSION_MEMO = 10_000
MAX_EPISODE_SEEDS = 2 ** 31  # the pool unseeded resets draw from when episode_seeds is not set
MAX_BEV_SIZE = 1024  # cells a side of the dict observation's raster: 12 MB of float32 per agent and frame
MAX_BYTES_PER_VALUE = 8  # a float64
MAX_CACHED_FRAMES = 10_000  # frames a cache pre-rolls per episode of live traffic, at its first reset
MAX_MEMORY = 10  # frames a receiver may keep fusing a partner's last message (1 s at 10 Hz; the observation's age cap)
# The default memory: a message that waited or was lost for a frame is bridged by the one before (200 ms at 10 Hz).
DEFAULT_MEMORY = 2
LATE_MERGES = ("own-first", "score")
MAP_COMPENSATIONS = ("auto", "none", "object-motion", "feature-flow")


@dataclass(frozen=True)
class SceneConfig:
    """Live highway-env traffic (``scenario``, ``n_cavs`` LiDAR vehicles, ``lidar``) or a recording
    (``data_dir``); episodes of at most ``max_cycles`` frames, drawn from ``range(episode_seeds)`` when set
    (at most 2**31); partners within ``communication_range`` metres; ``source_options``: keywords for the kind
    of source that serves the scene (live traffic: ``n_pedestrians``, ``substeps``, ``env_config``; see
    :mod:`coopenv.sources`)."""

    scenario: str = "intersection"
    n_cavs: int = 4
    data_dir: str | None = None
    lidar: object = "32"
    max_cycles: int = 100
    communication_range: float = 70.0
    episode_seeds: int | None = None
    source_options: Mapping | None = None

    def __post_init__(self):
        object.__setattr__(self, "max_cycles", integer(self.max_cycles, "max_cycles", 1))
        if non_negative_number(self.communication_range, "communication_range") == 0:
            raise ValueError("communication_range must be positive, got 0")
        object.__setattr__(self, "communication_range", float(self.communication_range))
        if self.episode_seeds is not None:
            seeds = integer(self.episode_seeds, "episode_seeds", 1)
            if seeds > MAX_EPISODE_SEEDS:
                raise ValueError(f"episode_seeds must be an integer from 1 to 2**31, got {seeds!r}")
            object.__setattr__(self, "episode_seeds", seeds)
        if self.source_options is not None and not isinstance(self.source_options, Mapping):
            raise ValueError(f"source_options must be a dict of keywords, got {type(self.source_options).__name__}")
        object.__setattr__(self, "source_options", MappingProxyType(dict(self.source_options or {})))


@dataclass(frozen=True)
class DetectorChoice:
    """``detector``: "oracle", a shipped name, a checkpoint path, a CooperativeDetector or a ready backend
    (:func:`coopenv.backends.make_backend` resolves it), on ``device`` (None: where it is, or the CPU);
    ``box_compensation``: every CAV tracks its own detections and sends each box with its velocity, and a
    receiver moves late boxes by velocity x age before merging (:mod:`coopenv.tracks`; False: merged where they
    were captured); ``late_merge``: how partners' boxes merge with the receiver's detections, "own-first" (a
    partner's box fills in what the receiver missed, never displaces what it found) or "score" (NMS by score
    over all, as OpenCOOD's late fusion); ``box_alignment``: a receiver moves each partner's boxes onto its own
    detections of the objects both found before merging, correcting the partner's reported pose, and fuses a map
    that carries its sender's boxes at the pose they align to (:mod:`perception.models.alignment`; False: placed
    at the reported pose); ``map_compensation``: "object-motion" (a map carries the sender's boxes
    and their velocities, and the receiver moves each object's cells by velocity x age), "feature-flow" (a map
    carries its change since the sender's previous frame, twice the values, and the receiver extrapolates it by
    the data's age: FFNet's feature flow, to first order), "none" (:mod:`perception.models.motion`) or "auto" (the
    default: feature-flow where the detector extrapolates maps and data can be late, else none)."""

    detector: object = DEFAULT_DETECTOR
    device: str | None = None
    box_compensation: bool = True
    late_merge: str = "own-first"
    box_alignment: bool = True
    map_compensation: str = "auto"

    def __post_init__(self):
        object.__setattr__(self, "box_compensation", flag(self.box_compensation, "box_compensation"))
        object.__setattr__(self, "box_alignment", flag(self.box_alignment, "box_alignment"))
        if self.late_merge not in LATE_MERGES:
            raise ValueError(f"late_merge must be one of {LATE_MERGES}, got {self.late_merge!r}")
        if self.map_compensation not in MAP_COMPENSATIONS:
            raise ValueError(f"map_compensation must be one of {MAP_COMPENSATIONS}, got {self.map_compensation!r}")

    def merge(self, conditions: Conditions) -> LateMerge:
        """How partners' boxes merge under these settings, aligned (with ``box_alignment``) under the accuracy
        ``conditions`` give partners' reported poses."""
        return LateMerge(own_first=self.late_merge == "own-first",
                         alignment_prior=conditions.pose_noise if self.box_alignment else None)

    def velocities_with(self, map_compensation: str) -> tuple[str, ...]:
        """The message kinds that carry the sender's boxes and their velocities under these settings and the map
        compensation in force (none: no tracks); maps carry them to be moved (object-motion) and aligned by them
        (object-motion and feature-flow)."""
        return (("boxes",) if self.box_compensation else ()) + (
            ("sparse", "full") if map_compensation in ("object-motion", "feature-flow") else ())

    def map_compensation_for(self, flow_pays: bool) -> str:
        """The map compensation in force: "auto" resolved (feature-flow where ``flow_pays``: the detector
        extrapolates maps and the channel can make data late), the others as they are."""
        if self.map_compensation != "auto":
            return self.map_compensation
        return "feature-flow" if flow_pays else "none"


@dataclass(frozen=True)
class AgentConfig:
    """What an agent sees and does: ``partners`` slots (None: every other CAV), ``action_mode`` "levels"
    (nothing / boxes / sparse / full per slot) or "whom" (full map or nothing), ``observation`` "flat" or
    "dict" (adds a ``bev_size`` raster, at most :data:`MAX_BEV_SIZE` cells a side), ``infos`` "flat" (the same
    keys on reset and every step, numbers and arrays per partner slot: :mod:`coopenv.infos`) or "rich" (dicts by
    partner id, with the detections and ground truth)."""

    partners: int | None = None
    action_mode: str = "levels"
    observation: str = "flat"
    bev_size: int = 32
    infos: str = "flat"

    def __post_init__(self):
        if self.action_mode not in ("levels", "whom"):
            raise ValueError(f"action_mode must be 'levels' or 'whom', got {self.action_mode!r}")
        if self.observation not in ("flat", "dict"):
            raise ValueError(f"observation must be 'flat' or 'dict', got {self.observation!r}")
        if self.infos not in ("flat", "rich"):
            raise ValueError(f"infos must be 'flat' or 'rich', got {self.infos!r}")
        if integer(self.bev_size, "bev_size", 1) > MAX_BEV_SIZE:
            raise ValueError(f"bev_size must be an integer from 1 to {MAX_BEV_SIZE}, got {self.bev_size!r}")
        object.__setattr__(self, "bev_size", int(self.bev_size))


@dataclass(frozen=True)
class ChannelConfig:
    """The links: ``budget`` bytes per frame (a link preset such as "dsrc-27", "cv2x-7.2", "dsrc-3.6", or a
    number of bytes up to :data:`~coopenv.comm.MAX_BUDGET`; after checking, the bytes), for all links on one
    medium with queues (``shared_channel``, the default: :mod:`coopenv.medium`) or per receiver
    (``shared_channel=False``); ``memory``: for how many frames a receiver fuses a partner's last message again,
    moved to its time, while nothing newer arrives from it (default :data:`DEFAULT_MEMORY`; 0: each message serves
    its frame only); the request ``levels`` (the sparse cell fractions between boxes and the
    full map: :class:`~coopenv.comm.MessageLevels`), ``bytes_per_value`` (1 to :data:`MAX_BYTES_PER_VALUE`)
    each; ``conditions`` (a preset name or a :class:`~coopenv.conditions.Conditions`) with
    ``pose_noise=(metres, degrees)``, ``latency=`` and ``loss=`` overriding its knobs (after checking,
    ``conditions`` is the resolved :class:`~coopenv.conditions.Conditions`). ``link``: the budget's
    :class:`~coopenv.comm.Link` (bytes per frame and the rate they stand for)."""

    budget: str | int = "cv2x-7.2"
    shared_channel: bool = True
    memory: int = DEFAULT_MEMORY
    levels: tuple[float, ...] | MessageLevels = DEFAULT_SPARSE
    bytes_per_value: int = 2
    conditions: str | Conditions = "v2x-vit"
    pose_noise: tuple[float, float] | None = None
    latency: bool | Latency | None = None
    loss: bool | Loss | None = None
    link: Link = field(init=False)

    def __post_init__(self):
        link = Link.of(self.budget)
        object.__setattr__(self, "link", link)
        object.__setattr__(self, "budget", link.frame_bytes)
        object.__setattr__(self, "shared_channel", flag(self.shared_channel, "shared_channel"))
        if integer(self.memory, "memory (frames)", 0) > MAX_MEMORY:
            raise ValueError(f"memory must be an integer from 0 to {MAX_MEMORY} frames, got {self.memory!r}")
        object.__setattr__(self, "memory", int(self.memory))
        if not isinstance(self.levels, MessageLevels):
            object.__setattr__(self, "levels", MessageLevels(self.levels))
        if integer(self.bytes_per_value, "bytes_per_value", 1) > MAX_BYTES_PER_VALUE:
            raise ValueError(f"bytes_per_value must be an integer from 1 to {MAX_BYTES_PER_VALUE}, "
                             f"got {self.bytes_per_value!r}")
        object.__setattr__(self, "bytes_per_value", int(self.bytes_per_value))
        object.__setattr__(self, "conditions", make_conditions(self.conditions, self.pose_noise, self.latency,
                                                               self.loss))


@dataclass(frozen=True)
class ScoringConfig:
    """How detections are scored: ``quality`` ("f1", "recall", "precision", "ap") at ``iou_threshold``, the
    first three counting the detections scored at least ``score_threshold`` (what a vehicle acts on; AP ranks
    them all)."""

    quality: str = "f1"
    iou_threshold: float = 0.5
    score_threshold: float = 0.5

    def __post_init__(self):
        if self.quality not in QUALITIES:
            raise ValueError(f"quality must be one of {QUALITIES}, got {self.quality!r}")
        if real_number(self.iou_threshold, "iou_threshold", 0.0, 1.0) == 0.0:
            raise ValueError(f"iou_threshold must be in (0, 1], got {self.iou_threshold!r}")
        object.__setattr__(self, "iou_threshold", float(self.iou_threshold))
        if real_number(self.score_threshold, "score_threshold", 0.0, 1.0) == 1.0:
            raise ValueError(f"score_threshold must be in [0, 1), got {self.score_threshold!r}")
        object.__setattr__(self, "score_threshold", float(self.score_threshold))


@dataclass(frozen=True)
class RewardConfig:
    """The reward: a :class:`~coopenv.rewards.Reward` given as ``reward``, or the default one from
    ``cost_weight`` (a price per budget's worth of bytes), ``drop_penalty`` (per dropped request) and
    ``team_reward`` (every agent gets the mean), checked even when ``reward`` is given; after checking,
    ``reward`` is the one in use."""

    cost_weight: float = 0.0
    drop_penalty: float = 0.1
    team_reward: bool = False
    reward: Reward | None = None

    def __post_init__(self):
        default = Reward(self.cost_weight, self.drop_penalty, self.team_reward)  # checks the three
        reward = default if self.reward is None else self.reward
        if not isinstance(reward, Reward):
            raise ValueError(f"reward must be a coopenv.rewards.Reward, got {type(reward).__name__}")
        object.__setattr__(self, "reward", reward)


@dataclass(frozen=True)
class MemoryConfig:
    """What is kept: ``cache`` pre-rolled episodes (a number, 0 for none, or a shared
    :class:`~coopenv.episode_cache.EpisodeCache`; with live traffic, episodes of at most :data:`MAX_CACHED_FRAMES`
    frames) and ``fusion_memo`` receiver visits of their fused results."""

    cache: object = 0
    fusion_memo: int = DEFAULT_FUSION_MEMO

    def __post_init__(self):
        cache = self.cache
        if not isinstance(cache, EpisodeCache) and (isinstance(cache, bool) or not isinstance(cache, int | np.integer)
                                                    or cache < 0):
            raise ValueError(f"cache must be a number of episodes or an EpisodeCache, got {cache!r}")
        object.__setattr__(self, "fusion_memo", integer(self.fusion_memo, "fusion_memo"))


_GROUPS = {"scene": SceneConfig, "detector": DetectorChoice, "agents": AgentConfig, "channel": ChannelConfig,
           "scoring": ScoringConfig, "rewarding": RewardConfig, "memory": MemoryConfig}


@dataclass(frozen=True)
class EnvConfig:
    """Every setting of one environment, by stage; ``render_mode`` None, "rgb_array" or "human". A cache of live
    traffic (no ``data_dir``) takes episodes of at most :data:`MAX_CACHED_FRAMES` frames."""

    scene: SceneConfig = SceneConfig()
    detector: DetectorChoice = DetectorChoice()
    agents: AgentConfig = AgentConfig()
    channel: ChannelConfig = ChannelConfig()
    scoring: ScoringConfig = ScoringConfig()
    rewarding: RewardConfig = RewardConfig()
    memory: MemoryConfig = MemoryConfig()
    render_mode: str | None = None

    def __post_init__(self):
        if self.render_mode not in (None, *RENDER_MODES):
            raise ValueError(f"render_mode must be one of {list(RENDER_MODES)} or None, got {self.render_mode!r}")
        cache, scene = self.memory.cache, self.scene
        cached = isinstance(cache, EpisodeCache) or cache > 0
        if cached and scene.data_dir is None and scene.max_cycles > MAX_CACHED_FRAMES:
            raise ValueError(f"max_cycles must be at most {MAX_CACHED_FRAMES:,} with a cache of live traffic (the "
                             f"cache pre-rolls whole episodes at reset), got {scene.max_cycles:,}; "
                             f"use cache=0 for longer episodes")

    @property
    def reward(self) -> Reward:
        return self.rewarding.reward

    @classmethod
    def from_keywords(cls, **keywords) -> EnvConfig:
        """The groups from the environment's flat keywords, each keyword to the group with a field of its name."""
        unknown = sorted(set(keywords) - set(KEYWORDS))
        if unknown:
            raise TypeError(f"unknown keyword{'s' * (len(unknown) > 1)} {', '.join(map(repr, unknown))}; "
                            f"the environment takes {', '.join(KEYWORDS)}")
        groups = {name: group(**{f.name: keywords[f.name] for f in fields(group) if f.init and f.name in keywords})
                  for name, group in _GROUPS.items()}
        return cls(**groups, render_mode=keywords.get("render_mode"))


def _keywords() -> dict[str, inspect.Parameter]:
    """Every keyword of the environment, with its default and annotation, read off the groups' fields."""
    out = {}
    for group in (*_GROUPS.values(), EnvConfig):
        for f in fields(group):
            if f.init and not (group is EnvConfig and f.name in _GROUPS):
                default = f.default if f.default is not MISSING else inspect.Parameter.empty
                out[f.name] = inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=default,
                                                annotation=f.type)
    return out


KEYWORDS: dict[str, inspect.Parameter] = _keywords()
