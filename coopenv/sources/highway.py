"""Live traffic from highway-env, seen through simulated 3D LiDARs on some of its vehicles.

highway-env's scenarios (intersection, highway, roundabout, merge) drive the traffic with their own vehicle
models (IDM + MOBIL), stepped at the perception rate with no ego: the scenario's ego vehicles become IDM
vehicles, and every frame is ``road.act(); road.step(1 / f)`` plus the scenario's spawn and clear hooks at the
scenario's own policy rate. ``n_cavs`` vehicles carry LiDARs; they stay for the whole episode (the clear hooks
spare them; at the end of its route a CAV follows highway-env's road graph, which at the intersection turns
it back in).

What cooperative perception needs and highway-env lacks is added here: static occluders (buildings at the
intersection's and roundabout's corners, street furniture, trees, noise barriers) that the LiDAR hits but that
are not :class:`~perception.datasets.scene.Objects`, and pedestrians who walk the intersection's sidewalks and cross
its crosswalks when no vehicle is near (while crossing they are obstacles highway-env's drivers brake for).

Frames: highway-env's plane has y pointing down the screen, so its right-hand traffic is mirrored in a
right-handed z-up frame; positions are converted with ``y -> -y`` and headings with ``yaw -> -heading``, and
traffic then drives on the right as in CARLA towns after conversion. Vehicle collisions are off (as
highway-fast-v0 does for its traffic): a crash stops a vehicle for good and jams the intersection within a
minute, which suits a 13-second RL episode but not a perception episode.

This module is the source itself; the scenario table is :mod:`coopenv.sources.scenarios` (drivers, layouts
and pedestrians in :mod:`~coopenv.sources.drivers`, :mod:`~coopenv.sources.layouts` and
:mod:`~coopenv.sources.pedestrians`), and :mod:`coopenv.sources.frame_assembly` turns boxes, statics and the
LiDAR into frames. It registers the ``highway`` source kind (:mod:`coopenv.sources.registry`): every scene
without a ``data_dir``.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import highway_env  # noqa: F401  (registers the scenarios with gymnasium)
import numpy as np

from coopenv.lidar import LidarSimulator
from coopenv.sources.drivers import class_path
from coopenv.sources.frame_assembly import REFLECTIVITY, Carrier, assemble_frame
from coopenv.sources.pedestrians import PEDESTRIAN_SIZE, Pedestrians
from coopenv.sources.registry import FALLBACK, SceneRequest, register_source
from coopenv.sources.scenarios import SCENARIOS
from perception.datasets.scene import PEDESTRIAN, VEHICLE, Frame
from perception.utils.validation import integer

__all__ = ["HighwaySource", "SCENARIOS", "VEHICLE_HEIGHT", "TRUCK_HEIGHT", "PEDESTRIAN_SIZE", "open_highway"]

VEHICLE_HEIGHT = 1.5            # cars; highway-env gives length and width only
TRUCK_HEIGHT = 3.2              # vehicles longer than TRUCK_LENGTH
TRUCK_LENGTH = 6.0
_TRAFFIC_DRAWS = 20  # tries to start a scenario with at least n_cavs vehicles


class HighwaySource:
    """Frames of a highway-env ``scenario`` (one of :data:`SCENARIOS`) at ``frame_rate`` Hz, with ``n_cavs``
    LiDAR-carrying vehicles. ``lidar`` defaults to the 32-channel preset; ``episode_frames`` bounds an
    episode (None: no end); ``n_pedestrians`` overrides the scenario's default (only the intersection has
    sidewalks); ``substeps`` simulation steps run per frame; ``env_config`` is merged into highway-env's
    configuration over the scenario's default traffic (e.g. ``{"vehicles_count": 20}``). Follows the
    :class:`FrameSource` protocol."""

    def __init__(self, scenario: str = "intersection", n_cavs: int = 4, seed: int | None = 0,
                 lidar: LidarSimulator | None = None, frame_rate: int = 10, episode_frames: int | None = None,
                 n_pedestrians: int | None = None, substeps: int = 1, env_config: dict | None = None):
        if scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {sorted(SCENARIOS)}, got {scenario!r}")
        self.scenario = scenario
        self.n_cavs = integer(n_cavs, "n_cavs", 1)
        self.substeps = integer(substeps, "substeps", 1)
        if episode_frames is not None:
            episode_frames = integer(episode_frames, "episode_frames", 1)
        self.episode_frames = episode_frames
        frame_rate = integer(frame_rate, "frame_rate", 1)   # highway-env needs an integer rate
        self.frame_rate = frame_rate
        spec = SCENARIOS[scenario]
        pedestrians = spec.pedestrians if n_pedestrians is None else integer(n_pedestrians, "n_pedestrians", 0)
        if pedestrians and spec.sidewalks is None:
            raise ValueError(f"n_pedestrians must be 0 for {scenario!r}, which has no sidewalks")
        self.n_pedestrians = pedestrians
        if lidar is None:
            lidar = LidarSimulator.preset("32")
        if not isinstance(lidar, LidarSimulator):
            raise ValueError(f"lidar must be a LidarSimulator, got {type(lidar).__name__}")
        self.lidar = lidar
        if env_config is not None and not isinstance(env_config, dict):
            raise ValueError(f"env_config must be a dict, got {type(env_config).__name__}")
        config = {**spec.traffic, **(env_config or {}),
                  "simulation_frequency": frame_rate * self.substeps,
                  "other_vehicles_type": class_path(spec.driver)}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.env = gym.make(spec.env_id, config=config, render_mode=None).unwrapped
        self._seeds = np.random.SeedSequence(None if seed is None else integer(seed, "seed", 0))
        self._frame_index: int | None = None
        self.static_boxes = np.zeros((0, 7))
        self._static_reflectivity = np.zeros(0)

    # -------------------------------------------------------------------------------- FrameSource
    @property
    def remaining(self) -> int | None:
        """Frames left in the episode (0 before the first reset); None when episodes have no end."""
        if self.episode_frames is None or self._frame_index is None:
            return None if self.episode_frames is None else 0
        return self.episode_frames - 1 - self._frame_index

    def reset(self, seed: int | None = None) -> Frame:
        """Start an episode (``seed``: reseed; None: the next episode of this source's seed) and return its
        first frame."""
        if seed is not None:
            self._seeds = np.random.SeedSequence(integer(seed, "seed", 0))
        episode = self._seeds.spawn(1)[0]
        env_seed, cav_seed, layout_seed, walk_seed, noise_seed = (int(s) for s in episode.generate_state(5))
        # A scenario may start with fewer vehicles than CAVs (intersection-v0 spawns at random): redraw the
        # traffic, deterministically, a bounded number of times.
        most = 0
        for attempt in range(_TRAFFIC_DRAWS):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.env.reset(seed=(env_seed + 7919 * attempt) % (2 ** 31))
            most = max(most, len(self.env.road.vehicles))
            if len(self.env.road.vehicles) >= self.n_cavs:
                break
        else:
            raise ValueError(f"n_cavs={self.n_cavs} but scenario {self.scenario!r} started with at most {most} "
                             f"vehicles in {_TRAFFIC_DRAWS} draws of its traffic")
        road = self.env.road
        self._road_steps = 0
        self._hook_every = max(1, round(self.env.config["simulation_frequency"] / self.env.config["policy_frequency"]))
        self._cav_vehicles = self._choose_cavs(np.random.default_rng(cav_seed))
        self.env.controlled_vehicles = list(self._cav_vehicles)     # the scenario's clear hook spares these
        for vehicle in road.vehicles:     # a crash in the scenario's own warm-up would stop a vehicle for good
            vehicle.check_collisions, vehicle.crashed = False, False

        spec = SCENARIOS[self.scenario]
        statics = spec.layout(self.env, np.random.default_rng(layout_seed))
        boxes, kinds = list(statics.boxes), list(statics.kinds)
        for obstacle in road.objects:   # highway-env's own road objects (the merge's lane-end barrier)
            boxes.append([obstacle.position[0], -obstacle.position[1], 0.5, obstacle.LENGTH, obstacle.WIDTH, 1.0,
                          -obstacle.heading])
            kinds.append("furniture")
        self.static_boxes = np.array(boxes, dtype=float).reshape(-1, 7)
        self.static_boxes.setflags(write=False)
        self._static_reflectivity = np.array([REFLECTIVITY[k] for k in kinds])

        self._pedestrians = None
        if spec.sidewalks is not None and self.n_pedestrians:
            self._pedestrians = Pedestrians(spec.sidewalks(), self.n_pedestrians, np.random.default_rng(walk_seed),
                                             road)
        self._ids: dict[int, tuple[object, int]] = {}
        self._next_id = 0
        self._pedestrian_ids = np.arange(self.n_pedestrians) + 1_000_000
        self._noise = np.random.default_rng(noise_seed)
        self._cav_names = [f"cav{k}" for k in range(len(self._cav_vehicles))]
        self._frame_index = 0
        return self._frame()

    def step(self) -> Frame:
        """Advance the traffic and pedestrians by one frame and return it."""
        if self._frame_index is None:
            raise RuntimeError("call reset() before step()")
        if self.remaining == 0:
            raise RuntimeError(f"the episode has ended after {self.episode_frames} frames; call reset()")
        road, dt = self.env.road, 1.0 / self.env.config["simulation_frequency"]
        for _ in range(self.substeps):
            road.act()
            road.step(dt)
            self._road_steps += 1
            if self._road_steps % self._hook_every == 0:
                self._scenario_hooks()
        if self._pedestrians is not None:
            xy, velocity = self._vehicle_states()
            self._pedestrians.step(1.0 / self.frame_rate, xy, velocity)
        self._frame_index += 1
        return self._frame()

    # ---------------------------------------------------------------------------------- internals
    def _scenario_hooks(self) -> None:
        """The scenario's own per-step spawn and clear hooks (intersection-v0 has both; the others none)."""
        env = self.env
        if hasattr(env, "_clear_vehicles"):
            env._clear_vehicles()
        if hasattr(env, "_spawn_vehicle"):
            before = len(env.road.vehicles)
            env._spawn_vehicle(spawn_probability=env.config["spawn_probability"])
            for vehicle in env.road.vehicles[before:]:
                vehicle.check_collisions = False

    def _choose_cavs(self, rng: np.random.Generator) -> list:
        """The scenario's egos, turned into IDM vehicles, then vehicles near the first one (a random pick
        among the nearest)."""
        road, driver = self.env.road, SCENARIOS[self.scenario].driver
        cavs = []
        for ego in self.env.controlled_vehicles:
            replacement = driver.create_from(ego)
            road.vehicles[road.vehicles.index(ego)] = replacement
            cavs.append(replacement)
        cavs = cavs[: self.n_cavs]
        others = [v for v in road.vehicles if v not in cavs]
        distance = np.array([np.linalg.norm(v.position - cavs[0].position) for v in others])
        nearest = np.argsort(distance, kind="stable")[: 2 * (self.n_cavs - len(cavs))]
        picked = np.sort(rng.choice(nearest, size=self.n_cavs - len(cavs), replace=False))
        return cavs + [others[i] for i in picked]

    def _vehicle_states(self) -> tuple[np.ndarray, np.ndarray]:
        vehicles = self.env.road.vehicles
        xy = np.array([[v.position[0], -v.position[1]] for v in vehicles]).reshape(-1, 2)
        velocity = np.array([[v.velocity[0], -v.velocity[1]] for v in vehicles]).reshape(-1, 2)
        return xy, velocity

    def _vehicle_boxes(self) -> tuple[np.ndarray, np.ndarray, list]:
        """(V, 7) boxes in the internal frame, their stable ids, and the vehicles themselves."""
        vehicles = list(self.env.road.vehicles)
        ids = {}
        for vehicle in vehicles:
            known = self._ids.get(id(vehicle))
            if known is None or known[0] is not vehicle:
                known = (vehicle, self._next_id)
                self._next_id += 1
            ids[id(vehicle)] = known
        self._ids = ids
        boxes = np.array([[v.position[0], -v.position[1], 0.0, v.LENGTH, v.WIDTH, 0.0, -v.heading]
                          for v in vehicles]).reshape(-1, 7)
        boxes[:, 5] = np.where(boxes[:, 3] > TRUCK_LENGTH, TRUCK_HEIGHT, VEHICLE_HEIGHT)
        boxes[:, 2] = boxes[:, 5] / 2
        boxes[:, 6] = (boxes[:, 6] + np.pi) % (2 * np.pi) - np.pi
        return boxes, np.array([ids[id(v)][1] for v in vehicles], dtype=np.int64), vehicles

    def _frame(self) -> Frame:
        vehicle_boxes, vehicle_ids, vehicles = self._vehicle_boxes()
        if self._pedestrians is not None:
            pedestrian_boxes = self._pedestrians.boxes()
        else:
            pedestrian_boxes = np.zeros((0, 7))
        object_boxes = np.vstack([vehicle_boxes, pedestrian_boxes])
        classes = np.r_[np.full(len(vehicle_boxes), VEHICLE), np.full(len(pedestrian_boxes), PEDESTRIAN)]
        ids = np.r_[vehicle_ids, self._pedestrian_ids[: len(pedestrian_boxes)]]
        present = [(name, vehicles.index(v)) for name, v in zip(self._cav_names, self._cav_vehicles, strict=True)
                   if any(v is other for other in vehicles)]
        carriers = [Carrier(name, row, float(vehicles[row].speed)) for name, row in present]
        return assemble_frame(self._frame_index / self.frame_rate, object_boxes, classes, ids, carriers,
                              self.static_boxes, self._static_reflectivity, self.lidar, self._noise)


# The keywords of HighwaySource that a scene's source_options may set.
HIGHWAY_OPTIONS = ("n_pedestrians", "substeps", "env_config")


@register_source("highway", claims=lambda request: request.data_dir is None, priority=FALLBACK)
def open_highway(request: SceneRequest):
    """Live ``request.scenario`` traffic with CAVs ``cav0 .. cav{n_cavs - 1}`` (at least two), episodes of
    ``max_cycles`` frames, the LiDAR a preset name or a :class:`LidarSimulator`; ``request.options`` may set
    :class:`HighwaySource`'s ``n_pedestrians``, ``substeps`` and ``env_config``. The scenario is checked when the
    first source is built."""
    unknown = sorted(set(request.options) - set(HIGHWAY_OPTIONS))
    if unknown:
        raise ValueError(f"source_options {unknown} are not options of live traffic; it takes {list(HIGHWAY_OPTIONS)}")
    n_cavs = integer(request.n_cavs, "n_cavs", 2)
    lidar = request.lidar
    sensor = lidar if isinstance(lidar, LidarSimulator) else LidarSimulator.preset(str(lidar))

    def make():
        return HighwaySource(scenario=request.scenario, n_cavs=n_cavs, lidar=sensor,
                             episode_frames=request.max_cycles, **request.options)

    return make, [f"cav{k}" for k in range(n_cavs)]
