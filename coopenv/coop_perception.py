"""coop_perception_v0: connected vehicles choose, every frame, what to request from each neighbour.

Agents are the CAV ids of the scene. Each frame every agent sees its own state and detections and, per
partner slot (the nearest partners within the communication range first), the partner's handshake; it
answers with a request level per slot. Requests are served cheapest first within the receiver's byte
budget, the receiver fuses what it got, and is rewarded for the detection quality that bought minus the
bytes (:mod:`coopenv.rewards`). A CAV that leaves a replayed scene terminates; every agent is truncated
after ``max_cycles`` frames or at the end of a recording.

    action_space(agent)       MultiDiscrete([L] * partners): 0 nothing, 1 boxes, then the sparse sizes of
                              ``levels`` ascending (default 0.5 %, 2 %, 10 % of the cells), last the full
                              map (L = 6 by default)
                              (MultiBinary(partners) with action_mode="whom": 1 = full map)
    observation_space(agent)  Box(len(EGO) + partners * len(SLOT)) (see coopenv.observation), or
                              Dict(vector=Box, bev=Box(0, 1, (3, S, S))) with observation="dict"

One step is a pipeline, one stage per line of :meth:`CoopPerceptionEnv.step` (the first five of ``_serve``):
requests -> channel -> fusion -> quality -> reward -> infos -> memory -> advance (docs/architecture.md).
``preview(actions)`` runs the first five alone and returns the rewards, changing nothing (for evaluation-only
oracles such as :mod:`coopenv.clairvoyant`).
Configuration is by keyword (see :class:`CoopPerceptionEnv`; grouped and checked in :mod:`coopenv.config`).
``parallel_env(**config)`` builds the parallel API, ``env(**config)`` the AEC one.
"""

from __future__ import annotations

import inspect
from collections import OrderedDict
from collections.abc import Hashable, Mapping
from dataclasses import dataclass, replace

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils import BaseWrapper, parallel_to_aec

from coopenv.backends import make_backend
from coopenv.channel import Channel, Requests, Served
from coopenv.comm import NOTHING
from coopenv.config import KEYWORDS, RENDER_MODES, EnvConfig
from coopenv.episode_cache import EpisodeCache, FramePrep, FusionMemo
from coopenv.infos import StepRecord, flat_infos, reset_infos, rich_infos
from coopenv.observation import (
    FrameView,
    Heard,
    bev_raster,
    bev_space,
    build_view,
    flat_space,
    observe,
    set_link_delays,
)
from coopenv.quality import qualities, step_qualities
from coopenv.rewards import Outcome, checked
from coopenv.sources.base import EpisodicSource
from coopenv.sources.registry import open_source
from coopenv.tracks import OwnTracks
from perception.models.head import Detections
from perception.models.structures import Request
from perception.utils.validation import integer

__all__ = ["CoopPerceptionEnv", "Snapshot", "parallel_env", "env"]


@dataclass
class Fused:
    """Stage 3's output, per live receiver (in agent order): its detections and, where already known, their
    quality (its ego-only quality where nothing arrived, the remembered one on a memo hit); ``unscored``: the
    positions stage 4 scores; ``pending``: the memo entries (key, positions) to keep once scored."""

    detections: list[Detections]
    quality: np.ndarray
    unscored: list[int]
    pending: list[tuple[Hashable, list[int]]]


@dataclass
class Stages:
    """Stages 1-5's outputs: what :meth:`CoopPerceptionEnv.step` reports and remembers, and
    :meth:`CoopPerceptionEnv.preview` reads the rewards of."""

    requests: Requests
    served: Served
    fused: Fused
    quality: np.ndarray
    rewards: np.ndarray
    terms: dict[str, np.ndarray]


@dataclass(frozen=True)
class Snapshot:
    """:meth:`CoopPerceptionEnv.snapshot`: what a step changes, to put back."""

    episode: tuple
    t: int
    agents: tuple[str, ...]
    heard: dict
    load: dict
    record: StepRecord | None
    last: dict
    channel: object


class CoopPerceptionEnv(ParallelEnv):
    """The parallel environment.

    Scene: ``scenario`` (intersection, highway, roundabout, merge) with ``n_cavs`` LiDAR vehicles
    (``lidar``: a preset "16" / "32" / "64" or a LidarSimulator), or a recording in ``data_dir`` (OPV2V
    folders, CODD files, ``coopenv export`` output). ``detector``: "oracle", a shipped name, a checkpoint path or a
    CooperativeDetector. ``partners``: slots per agent (default n_cavs - 1). ``budget``: bytes per frame or a
    link preset ("dsrc-27", "cv2x-7.2", "dsrc-3.6"), per receiver, or for all links at once with
    ``shared_channel``. ``quality`` ("f1", "recall", "precision", "ap") at ``iou_threshold``, the first three
    counting the detections scored at least ``score_threshold`` (what a vehicle acts on; AP ranks them all);
    ``cost_weight`` (lambda, a price per budget's worth of bytes; default 0, the budget being the constraint) and
    ``drop_penalty`` shape the default reward; ``team_reward`` gives every agent the mean; ``reward``: a
    :class:`~coopenv.rewards.Reward` instance instead (then those three are unused). ``levels``: the sparse sizes
    (cell fractions) between boxes and the full map; ``conditions`` ("ideal", "v2x-vit", "harsh" or a
    :class:`~coopenv.conditions.Conditions`) with ``pose_noise=(metres, degrees)``, ``latency=`` and ``loss=``
    overriding its knobs (:mod:`coopenv.conditions`).
    ``cache`` keeps that many pre-rolled episodes (traffic, LiDAR, per-frame detector work) by seed,
    so that revisiting a seed costs no simulation; cached and live runs agree exactly. An
    :class:`~coopenv.episode_cache.EpisodeCache` may be shared by environments with the same detector.
    ``episode_seeds``: unseeded resets draw their episode seed from ``range(episode_seeds)`` (a fixed pool
    of scenes, which ``cache`` then holds), instead of from all seeds. ``fusion_memo``: in pre-rolled episodes,
    keep the fused detections (and their quality) of that many receiver visits, least recently used out, by
    exactly what was fused (frame, receiver, each served sender and level, which under the conditions
    determine every delivery's loss, capture frame and reported pose),
    so that a repeated request costs a lookup (0: off; never used for live traffic); results are the same
    either way. ``env.fusion_memo.stats()`` counts its hits. ``source_options``: keywords for the kind of source
    that serves the scene. Each keyword is a field of one group of :mod:`coopenv.config`, which checks it; an
    unknown keyword is refused with the list of known ones.
    """

    metadata = {"name": "coop_perception_v0", "render_modes": list(RENDER_MODES), "render_fps": 10,
                "is_parallelizable": True}

    def __init__(self, **config):
        self.config = config = EnvConfig.from_keywords(**config)
        self.reward = config.reward
        self.render_mode = config.render_mode
        self.max_cycles = config.scene.max_cycles  # PettingZoo's API test sets it
        self.backend = make_backend(config.detector.detector, device=config.detector.device,
                                    bytes_per_value=config.channel.bytes_per_value)
        scene, channel = config.scene, config.channel
        # The map compensation in force ("auto": feature flow where this detector extrapolates maps and data can be
        # late).
        self.map_compensation = compensation = config.detector.map_compensation_for(
            self.backend.extrapolates_maps and not channel.conditions.ideal)
        built = {"none": True, "object-motion": self.backend.moves_map_objects,
                 "feature-flow": self.backend.extrapolates_maps}[compensation]
        if not built:
            raise ValueError(f"map_compensation={compensation!r} is not built for the {self.backend.name} detector "
                             f"(it needs the oracle or a learned detector that fuses one map)")
        # A map sent with its feature flow carries twice the values.
        self.payload = replace(self.backend.payload, values_per_cell=2 * self.backend.payload.values_per_cell) \
            if compensation == "feature-flow" else self.backend.payload
        self.channel = Channel(channel.link, channel.levels, channel.conditions, self.payload,
                               channel.shared_channel, config.detector.velocities_with(compensation),
                               compensation == "feature-flow", memory=channel.memory)
        self._tracks = OwnTracks() if self.channel.velocities_with else None
        self._merge = config.detector.merge(config.channel.conditions)
        self._make_source, self.possible_agents = open_source(scenario=scene.scenario, n_cavs=scene.n_cavs,
                                                              data_dir=scene.data_dir, lidar=scene.lidar,
                                                              max_cycles=scene.max_cycles,
                                                              options=scene.source_options)
        partners, others = config.agents.partners, len(self.possible_agents) - 1
        if partners is not None and (isinstance(partners, bool) or not isinstance(partners, int | np.integer)
                                     or not 1 <= partners <= others):
            raise ValueError(f"partners must be an integer from 1 to {others} (the scene has "
                             f"{len(self.possible_agents)} CAVs), got {partners!r}")
        self.partners = others if partners is None else int(partners)
        if self.partners < 1:
            raise ValueError(f"partners must be >= 1 (the scene has {len(self.possible_agents)} CAVs)")
        vector = flat_space(self.partners)
        self._observation_space = spaces.Dict({"vector": vector, "bev": bev_space(self.bev_size)}) \
            if self.observation_mode == "dict" else vector
        self._action_space = spaces.MultiBinary(self.partners) if self.action_mode == "whom" else \
            spaces.MultiDiscrete([self.levels.count] * self.partners)
        cache = config.memory.cache
        self._cache = cache if isinstance(cache, EpisodeCache) else EpisodeCache(cache) if cache else None
        self.fusion_memo = FusionMemo(config.memory.fusion_memo)
        self._episode_key: tuple | None = None
        self._level_names = self.levels.names
        if self._cache is not None:
            s = config.scoring
            self._cache.bind((id(self.backend), s.quality, s.iou_threshold, s.score_threshold, scene.data_dir,
                              scene.scenario, scene.n_cavs, scene.max_cycles, repr(scene.lidar),
                              repr(sorted(scene.source_options.items()))))
        self._source = None
        self._views: OrderedDict[tuple, list[FrameView]] = OrderedDict()  # this env's views of cached episodes
        self._episode: list[FrameView] | None = None
        self._current: FrameView | None = None
        self._rng: np.random.Generator | None = None
        self._seed: int | None = None
        self._t = 0
        self.agents: list[str] = []
        self._renderer = None
        self._last: dict = {}
        self._record: StepRecord | None = None
        self._term_names = list(self.reward.terms(Outcome(np.zeros(1), np.zeros(1), np.zeros(1), 1, np.zeros(1))))

    # The settings other code reads, by their keyword names.
    budget = property(lambda self: self.config.channel.budget, doc="Bytes per frame (per receiver, or shared).")
    levels = property(lambda self: self.config.channel.levels, doc="The request levels (MessageLevels).")
    action_mode = property(lambda self: self.config.agents.action_mode)
    observation_mode = property(lambda self: self.config.agents.observation)
    bev_size = property(lambda self: self.config.agents.bev_size)

    # ------------------------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_space

    # ------------------------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start an episode. ``seed`` picks the traffic (or the recorded episode) and seeds the draws of
        later unseeded resets; None continues them (or draws from the OS at first). With a recording,
        ``options={"episode": name}`` replays that episode."""
        if seed is not None:
            seed = integer(seed, "seed (or None)")
            self._rng = np.random.default_rng(int(seed))
        elif self._rng is None:
            self._rng = np.random.default_rng()
        pool = self.config.scene.episode_seeds or 2 ** 31
        self._seed = int(seed) if seed is not None else int(self._rng.integers(pool))
        episode = (options or {}).get("episode")
        if episode is not None and self.config.scene.data_dir is None:
            raise ValueError("options['episode'] names a recorded episode; this scene is live traffic")
        self._t = 0
        self.channel.start(self._seed)
        if self._tracks is not None:
            self._tracks.reset()
        if self._cache is not None:
            key = (self._seed, episode)
            preps = self._cache.get(key, lambda: self._roll_episode(episode))
            if key not in self._views:
                self._views[key] = [self._view(p, t) for t, p in enumerate(preps)]
                while len(self._views) > self._cache.capacity:
                    self._views.popitem(last=False)
            self._episode = self._views[key]
            self._episode_key = key
            self.channel.hold(self._episode)
        else:
            self._episode = None
            self._episode_key = None
            self._current = self._view(self._prepare(self._first_frame(episode), 0), 0)
            self.channel.advance(self._current)
        view = self._now()
        self.agents = list(view.ids)
        self._heard: dict[str, dict[str, Heard]] = {agent: {} for agent in self.possible_agents}
        self._load = dict.fromkeys(self.possible_agents, 0.0)
        self._last = {}
        observations = {agent: self._observe(view, agent) for agent in self.agents}
        self._record = None
        infos = {agent: {"frame": 0} for agent in self.agents} if self.config.agents.infos == "rich" else \
            reset_infos(view, self.agents, self.possible_agents, self.budget, self._term_names)
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def step(self, actions: dict):
        """Serve every live agent's requests on the current frame, reward, and move to the next frame."""
        if not self.agents:
            raise RuntimeError("the episode is over (no live agents); call reset()")
        view = self._now()
        s = self._serve(view, actions)  # stages 1-5: requests, channel, fusion, quality, reward
        self._record = StepRecord(self._t, view, s.requests, s.served, s.fused.detections, s.quality, s.terms)
        infos = self._infos(self._record)
        self.channel.commit(s.served)
        self._remember(view, s.served, s.fused.detections, s.rewards)
        return self._advance(view, s.rewards, infos)

    def preview(self, actions: dict) -> dict[str, float]:
        """For evaluation-only oracles (the clairvoyant baseline, :mod:`coopenv.clairvoyant`): the reward of each
        live agent that ``step(actions)`` would give now, through the step's own stages 1-5 (requests, channel,
        fusion, quality, reward), with no side effect: nothing advances, is observed or remembered (slot ages,
        the render's frame), and a later ``step`` gives what it gives without the preview. In pre-rolled episodes
        the fusion memo keeps (and counts) what a preview fused, so that repeating it, or stepping it, costs a
        lookup. The reward reads the ground truth: a policy that calls this is a bound, not a vehicle's policy."""
        if not self.agents:
            raise RuntimeError("the episode is over (no live agents); call reset()")
        rewards = self._serve(self._now(), actions).rewards.tolist()
        return dict(zip(self.agents, rewards, strict=True))

    def snapshot(self) -> Snapshot:
        """The episode's state between two steps (its frame, the live agents, the channel's queue and memory, what
        each receiver heard and the load it saw), so that an evaluation-only search can step ahead and
        :meth:`restore` it (:class:`~coopenv.clairvoyant.Clairvoyant` with a ``horizon``). Pre-rolled episodes
        only (``cache`` >= 1): live traffic cannot go back."""
        if self._episode is None:
            raise ValueError("snapshot() needs a pre-rolled episode (cache >= 1): live traffic cannot go back")
        heard = {agent: {k: replace(h) for k, h in partners.items()} for agent, partners in self._heard.items()}
        return Snapshot(self._episode_key, self._t, tuple(self.agents), heard, dict(self._load), self._record,
                        self._last, self.channel.snapshot())

    def restore(self, snapshot: Snapshot) -> None:
        """Go back to a :meth:`snapshot` of the current episode."""
        if not isinstance(snapshot, Snapshot) or snapshot.episode != self._episode_key or self._episode is None:
            raise ValueError("restore() takes a snapshot() of the current pre-rolled episode")
        self._t, self.agents, self._load = snapshot.t, list(snapshot.agents), dict(snapshot.load)
        self._heard = {agent: {k: replace(h) for k, h in partners.items()}
                       for agent, partners in snapshot.heard.items()}
        self._record, self._last = snapshot.record, snapshot.last
        self.channel.restore(snapshot.channel)

    @property
    def scene_frame(self):
        """The scene's frame (a :class:`perception.Frame`: CAVs, points, poses, objects) that the next ``step``
        serves and scores; for evaluation that reads the scene itself (:mod:`policies.compare`)."""
        if self._seed is None:
            raise RuntimeError("call reset() before reading scene_frame")
        return self._now().frame

    @property
    def independent_rewards(self) -> bool:
        """Whether each agent's reward depends on its own action alone (a budget per receiver, no team reward,
        fusion per receiver: a batch-invariant backend), so that one :meth:`preview` can try a candidate of every
        agent at once. A custom :class:`~coopenv.rewards.Reward` whose terms mix agents must set ``team``."""
        return not self.config.channel.shared_channel and not self.reward.team and self.backend.batch_invariant

    # ------------------------------------------------------------------------------------ the step's stages
    def _serve(self, view: FrameView, actions: dict) -> Stages:
        """Stages 1-5 on the current frame, shared by :meth:`step` and :meth:`preview`: nothing here changes
        what the environment remembers (the fusion memo, which changes no result, aside)."""
        requests = self._requests(view, actions)
        served = self.channel.serve(view, requests, [view.index[a] for a in self.agents])
        fused = self._fuse(view, served)
        quality = self._quality(view, fused)
        rewards, terms = checked(self.reward, self.reward(self._outcome(view, served, quality)), len(self.agents))
        return Stages(requests, served, fused, quality, rewards, terms)

    def _requests(self, view: FrameView, actions: dict) -> Requests:
        """Requests: every live agent's action as levels per slot, and the requests to partners in a slot."""
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict of the live agents' actions (agent name: action), "
                             f"got {type(actions).__name__}")
        unknown = [key for key in actions if key not in self.possible_agents]
        if unknown:
            raise ValueError(f"actions name no agent of this scene: {', '.join(sorted(map(repr, unknown)))}; "
                             f"the live agents are {self.agents}")
        per_slot = {agent: self._checked_action(agent, actions) for agent in self.agents}
        live = np.array([view.index[a] for a in self.agents], dtype=np.int64)
        asked = np.stack([per_slot[a] for a in self.agents]).reshape(len(live), self.partners)
        slots = view.slots[live]
        wanted = (asked != NOTHING) & (slots >= 0)  # row-major: agent order, then slot order
        receivers = np.broadcast_to(live[:, None], wanted.shape)[wanted]
        senders, asked = slots[wanted], asked[wanted]
        return Requests(per_slot, receivers, senders, asked, view.costs[senders, asked].astype(np.int64))

    def _fuse(self, view: FrameView, served: Served) -> Fused:
        """Fusion: each live receiver's detections with what reached it (its own where nothing did, scored
        already: its ego-only quality); the receivers that got something are fused in one batch, those the
        fusion memo holds (pre-rolled episodes) looked up instead."""
        live = [view.index[a] for a in self.agents]
        detections = [view.ego_detections[i] for i in live]
        quality = view.ego_quality[live].astype(np.float64)
        got = [j for j, i in enumerate(live) if served.arrived(i) or served.held.get(i)]
        pending: list[tuple[Hashable, list[int]]] = []
        todo = got
        if got and self.fusion_memo and self._episode is not None:
            # A backend whose receivers do not depend on who else is in the batch is remembered per receiver;
            # any other per frame (the whole batch, so that the memo gives what fusing the batch gives).
            groups = [[j] for j in got] if self.backend.batch_invariant else [got]
            todo = []
            for group in groups:
                key = (self._episode_key, self._t, tuple((live[j], self._arrived_key(served, live[j])) for j in group))
                remembered = self.fusion_memo.get(key)
                if remembered is None:
                    todo += group
                    pending.append((key, group))
                    continue
                for j, (d, q) in zip(group, remembered, strict=True):
                    detections[j], quality[j] = d, q
        if todo:
            for j, d in zip(todo, self._detect(view, served, [live[j] for j in todo]), strict=True):
                detections[j] = d
        return Fused(detections, quality, todo, pending)

    def _detect(self, view: FrameView, served: Served, receivers: list[int]) -> list[Detections]:
        """The backend's detections of ``receivers`` (each got something), fused in one batch."""
        if served.deliveries is None:
            levels = self.levels
            return self.backend.detect(view.state, [
                Request(i, {k: levels.kind(level) for k, level in served.transmitted[i].items()},
                        fractions={k: levels.fraction(level) for k, level in served.transmitted[i].items()
                                   if levels.kind(level) == "sparse"})
                for i in receivers], merge=self._merge)
        return self.backend.detect_delivered(view.state, receivers,
                                             [[*served.deliveries[i].values(), *served.held.get(i, {}).values()]
                                              for i in receivers], merge=self._merge)

    @staticmethod
    def _arrived_key(served: Served, receiver: int) -> tuple:
        """What reached ``receiver`` in a pre-rolled episode, named by what it was served, in order: each
        sender's index and level. Under conditions that names each delivery exactly: which messages are lost,
        their latency, the frame their data were captured in and the pose reported with it are pure functions
        of the episode, the frame, the link and the level (the draws are seeded by them, the whole episode is
        held), so the key needs no capture frame or pose; a message that waited in the shared medium's queue is
        named by its data's age too."""
        if served.deliveries is None:
            return tuple(served.transmitted[receiver].items())
        got = served.deliveries[receiver]
        held = tuple(("held", k, d.kind, d.fraction, d.age_ms) for k, d in served.held.get(receiver, {}).items())
        return tuple((k, level, got[k].age_ms if k in got else None)
                     for k, level in served.transmitted[receiver].items()) + held

    def _quality(self, view: FrameView, fused: Fused) -> np.ndarray:
        """Quality: each live receiver's detections against its ground truth (those not known yet scored in
        one batch); what was fused this step is remembered with its quality."""
        quality = fused.quality
        if fused.unscored:
            s = self.config.scoring
            receivers = [view.index[self.agents[j]] for j in fused.unscored]
            quality[fused.unscored] = step_qualities([fused.detections[j] for j in fused.unscored],
                                                     [view.ground_truth[i] for i in receivers],
                                                     s.quality, s.iou_threshold, s.score_threshold)
        for key, group in fused.pending:
            self.fusion_memo.put(key, tuple((_read_only(fused.detections[j]), quality[j]) for j in group))
        return quality

    def _outcome(self, view: FrameView, served: Served, quality: np.ndarray) -> Outcome:
        """What the reward reads, per live receiver."""
        live = [view.index[a] for a in self.agents]
        return Outcome(quality, view.ego_quality[live], served.allocation.bytes[live], self.budget,
                       served.allocation.dropped[live])

    def _infos(self, record: StepRecord) -> dict[str, dict]:
        """Infos of one step, flat or rich as ``infos`` says (:mod:`coopenv.infos`)."""
        if self.config.agents.infos == "rich":
            return rich_infos(record, self.agents, self._level_names, self.budget)
        return flat_infos(record, self.agents, self.possible_agents, self.budget)

    def details(self) -> dict[str, dict]:
        """The last step's rich infos (dicts by partner id, detections and ground truth), whatever ``infos``
        says; empty before the first step of an episode."""
        if self._record is None:
            return {}
        return rich_infos(self._record, list(self._record.requests.per_slot), self._level_names, self.budget)

    def _remember(self, view: FrameView, served: Served, detections: list[Detections], rewards) -> None:
        """Memory: what each receiver heard from its partners and the load it saw (observed next frame), and what
        the render shows (what each receiver was sent, what arrived of it, its detections, the bytes and the step's
        mean reward)."""
        for agent in self.agents:
            i = view.index[agent]
            heard = self._heard[agent]
            for k in served.arrived(i):
                partner = heard.setdefault(view.ids[k], Heard())
                partner.data = self._t
                if self.levels.kind(served.transmitted[i][k]) != "boxes":
                    partner.map = self._t
            self._load[agent] = served.on_air(i)[0] / self.budget
        live = [view.index[a] for a in self.agents]
        kinds = {i: {k: self.levels.kind(level) for k, level in got.items()} for i, got in served.transmitted.items()}
        self._last = {"kinds": kinds, "arrived": {i: set(served.arrived(i)) for i in kinds},
                      "detections": dict(zip(live, detections, strict=True)), "bytes": served.allocation.bytes,
                      "reward": float(np.mean(rewards)) if len(rewards) else 0.0}

    def _advance(self, view: FrameView, rewards: np.ndarray, infos: dict):
        """Advance: move to the next frame (or end the episode) and observe it."""
        before = list(self.agents)
        truncated = self._t + 1 >= self.max_cycles or not self._has_next()
        next_view = None
        if not truncated:
            self._t += 1
            if self._episode is None:
                self._current = self._view(self._prepare(self._source.step(), self._t), self._t)
            self.channel.advance(self._current if self._episode is None else None)
            next_view = self._now()
        terminations = {a: bool(next_view is not None and a not in next_view.index) for a in before}
        truncations = {a: truncated for a in before}
        self.agents = [a for a in before if not terminations[a] and not truncations[a]]
        shown = next_view if next_view is not None else view
        observations = {a: self._observe(shown, a) if a in shown.index else self._observe(view, a) for a in before}
        rewards_out = {a: float(rewards[j]) for j, a in enumerate(before)}
        if self.render_mode == "human":
            self.render()
        return observations, rewards_out, terminations, truncations, infos

    def render(self, mode: str | None = None):
        """A bird's-eye view of the current frame (``rgb_array``: an (H, W, 3) uint8 array; ``human``: a
        window). Accepts an optional mode for RLlib's ``render(None)``."""
        mode = mode or self.render_mode
        if mode is None:
            return None
        if self._seed is None:
            raise RuntimeError("call reset() before render()")
        from coopenv.render import render_view

        image = render_view(self._now(), self._last, self.budget, self.backend.extent)
        if mode == "human":
            from coopenv.render import show

            self._renderer = show(image, self._renderer)
            return None
        return image

    def close(self) -> None:
        if self._renderer is not None:
            from coopenv.render import close

            close(self._renderer)
            self._renderer = None

    # ------------------------------------------------------------------------------------ internals
    def _checked_action(self, agent: str, actions: dict) -> np.ndarray:
        """The agent's action as request levels per slot, checked against its action space."""
        if agent not in actions:
            raise ValueError(f"no action for live agent {agent!r}; got actions for {sorted(actions)}")
        action = np.asarray(actions[agent])
        if action.shape != (self.partners,):
            raise ValueError(f"action of {agent!r} must have shape ({self.partners},), got {action.shape}")
        if action.dtype.kind not in "biu" and not (action.dtype.kind == "f" and np.all(action == np.round(action))):
            raise ValueError(f"action of {agent!r} must hold integers, got dtype {action.dtype}")
        high = 1 if self.action_mode == "whom" else self.levels.full
        values = action.tolist()  # a few slots: cheaper in Python than as array reductions
        if min(values) < 0 or max(values) > high:
            raise ValueError(f"action of {agent!r} must be in [0, {high}] per slot, got {values}")
        action = action.astype(np.int64)
        return np.where(action > 0, self.levels.full, NOTHING) if self.action_mode == "whom" else action

    def _observe(self, view: FrameView, agent: str):
        i = view.index[agent]
        heard = self._heard[agent]
        for k in view.slots[i][view.valid[i]].tolist():
            heard.setdefault(view.ids[k], Heard()).see(self._t)
        queue = self.channel.backlog.messages
        waiting = {m.sender for m in queue if agent in m.receivers}
        backlog = sum(m.cost for m in queue if m.sender == agent) / self.channel.link.frame_bytes
        vector = observe(view, i, self._t, heard, waiting, backlog, self._load[agent])
        if self.observation_mode == "dict":
            return {"vector": vector, "bev": bev_raster(view, i, self.bev_size, self.backend.extent)}
        return vector

    def _prepare(self, frame, t: int) -> FramePrep:
        """The per-frame work, done once: the backend's encoding and own detections, the ground truth and
        the ego-only quality."""
        state, ego_detections = self.backend.prepare(frame, key=self._seed * 100003 + t)
        x0, y0, x1, y1 = self.backend.extent
        ground_truth = [(boxes, classes) for boxes, classes, _ in frame.ground_truths((x0, x1), (y0, y1))]
        scoring = self.config.scoring
        ego_quality = qualities(ego_detections, ground_truth, scoring.quality, scoring.iou_threshold,
                                scoring.score_threshold)
        return FramePrep(frame, state, ego_detections, ground_truth, ego_quality)

    def _view(self, prep: FramePrep, t: int) -> FrameView:
        """Prepared frame ``t`` as this environment sees it (costs against its budget, its slots, and each
        link's delay this frame as the partner's handshake measured it)."""
        view = build_view(prep.frame, prep.state, prep.ego_detections, prep.ground_truth, prep.ego_quality,
                          self.payload, self.levels, self.budget, self.partners,
                          self.config.scene.communication_range, self.backend.extent,
                          boxes_with_maps="full" in self.channel.velocities_with, shared=self.channel.shared)
        set_link_delays(view, self.channel.link_delays(view, t))
        if self._tracks is not None:
            view.velocities = self._tracks.update(prep.frame, prep.ego_detections)
        return view

    def _now(self) -> FrameView:
        return self._episode[self._t] if self._episode is not None else self._current

    def _live_source(self):
        if self._source is None:
            self._source = self._make_source()
        return self._source

    def _has_next(self) -> bool:
        if self._episode is not None:
            return self._t + 1 < len(self._episode)
        remaining = self._source.remaining
        return remaining is None or remaining > 0

    def _first_frame(self, episode: str | None):
        source = self._live_source()
        if isinstance(source, EpisodicSource):
            return source.reset(self._seed, episode=episode)
        return source.reset(self._seed)

    def _roll_episode(self, episode: str | None) -> list[FramePrep]:
        """Every frame of the seed's episode (up to ``max_cycles``), prepared, for the cache."""
        source = self._live_source()
        preps = [self._prepare(self._first_frame(episode), 0)]
        while len(preps) < self.max_cycles and (source.remaining is None or source.remaining > 0):
            preps.append(self._prepare(source.step(), len(preps)))
        return preps


def _read_only(detections: Detections) -> Detections:
    """``detections`` with its arrays made read-only: the fusion memo hands the same ones out again."""
    for array in (detections.boxes, detections.scores, detections.labels):
        if isinstance(array, np.ndarray):
            array.flags.writeable = False
    return detections


# The keywords as the signature shows them (help(), IDEs), read off the config groups' fields.
CoopPerceptionEnv.__init__.__signature__ = inspect.Signature(
    [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD), *KEYWORDS.values()])


def parallel_env(**config) -> CoopPerceptionEnv:
    """The parallel environment (see :class:`CoopPerceptionEnv` for the keywords)."""
    return CoopPerceptionEnv(**config)


class _ActionsCheckedAtOnce(BaseWrapper):
    """AEC: each agent's action is checked when that agent steps (``parallel_to_aec`` would only raise when
    the last agent of the cycle steps, naming nobody)."""

    def __init__(self, aec, parallel: CoopPerceptionEnv):
        super().__init__(aec)
        self._parallel = parallel

    def step(self, action) -> None:
        agent = self.env.agent_selection
        if action is not None and agent in self._parallel.agents:
            self._parallel._checked_action(agent, {agent: action})
        self.env.step(action)


def env(**config):
    """The AEC environment: :func:`parallel_env` through PettingZoo's ``parallel_to_aec`` (order-enforcing),
    each action checked as its agent steps."""
    parallel = parallel_env(**config)
    return _ActionsCheckedAtOnce(parallel_to_aec(parallel), parallel)
