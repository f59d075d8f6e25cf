"""Live traffic from highway-env, seen through simulated 3D LiDARs on some of its vehicles.

highway-env's scenarios (intersection, highway, roundabout, merge) drive the traffic with their own vehicle
models (IDM + MOBIL), stepped at the perception rate with no ego: the scenario's ego vehicles become IDM
vehicles, and every frame is ``road.act(); road.step(1 / f)`` plus the scenario's spawn and clear hooks at the
scenario's own policy rate. ``n_cavs`` vehicles carry LiDARs; they stay for the whole episode (the clear hooks
spare them; at the end of its route a CAV follows highway-env's road graph, which at the intersection turns
it back in).

What cooperative perception needs and highway-env lacks is added here: static occluders (buildings at the
intersection's and roundabout's corners, street furniture, trees, noise barriers) that the LiDAR hits but that
are not :class:`~perception.scene.Objects`, and pedestrians who walk the intersection's sidewalks and cross
its crosswalks when no vehicle is near (while crossing they are obstacles highway-env's drivers brake for).

Frames: highway-env's plane has y pointing down the screen, so its right-hand traffic is mirrored in a
right-handed z-up frame; positions are converted with ``y -> -y`` and headings with ``yaw -> -heading``, and
traffic then drives on the right as in CARLA towns after conversion. Vehicle collisions are off (as
highway-fast-v0 does for its traffic): a crash stops a vehicle for good and jams the intersection within a
minute, which suits a 13-second RL episode but not a perception episode.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
import highway_env  # noqa: F401  (registers the scenarios with gymnasium)
import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle

from coopenv.lidar import LidarSimulator
from perception.geometry import pose_matrix
from perception.scene import CAV, PEDESTRIAN, VEHICLE, Frame, Objects

__all__ = ["HighwaySource", "SCENARIOS", "VEHICLE_HEIGHT", "TRUCK_HEIGHT", "PEDESTRIAN_SIZE"]

VEHICLE_HEIGHT = 1.5            # cars; highway-env gives length and width only
TRUCK_HEIGHT = 3.2              # vehicles longer than TRUCK_LENGTH
TRUCK_LENGTH = 6.0
PEDESTRIAN_SIZE = (0.6, 0.6, 1.7)
_TRAFFIC_DRAWS = 20  # tries to start a scenario with at least n_cavs vehicles
REFLECTIVITY = {"vehicle": 0.6, "pedestrian": 0.4, "building": 0.35, "furniture": 0.5, "vegetation": 0.3}

# The IDM parameters intersection-v0 overwrites on its vehicle class. Each scenario drives its own subclass,
# so one scenario's settings never reach another built later in the same process, nor highway-env's class.
_IDM_DEFAULTS = {name: getattr(IDMVehicle, name) for name in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")}


def _driver_class(name: str) -> type:
    cls = type(name, (IDMVehicle,), dict(_IDM_DEFAULTS))
    cls.__module__ = __name__
    globals()[name] = cls
    return cls


# ---------------------------------------------------------------------------------------------- layouts
# Static boxes (x, y, z, l, w, h, yaw) in the internal frame, with a kind naming their reflectivity. The
# layouts keep clear of the lanes: tests check every box against every lane of its scenario.

@dataclass
class _Statics:
    boxes: list = field(default_factory=list)
    kinds: list = field(default_factory=list)

    def add(self, x, y, length, width, height, yaw=0.0, kind="furniture", bottom=0.0):
        self.boxes.append([x, y, bottom + height / 2, length, width, height, yaw])
        self.kinds.append(kind)

    def tree(self, x, y, rng):
        crown = rng.uniform(2.0, 2.6)
        self.add(x, y, 0.35, 0.35, 2.6, kind="vegetation")
        self.add(x, y, crown, crown, rng.uniform(2.0, 3.5), rng.uniform(0, np.pi / 2), "vegetation", bottom=2.6)

    def furniture_along(self, start, end, rng, spacing=(8.0, 22.0), trees=0.4):
        """Street furniture and trees on the line from ``start`` to ``end``, oriented along it."""
        start, end = np.asarray(start, float), np.asarray(end, float)
        length = np.linalg.norm(end - start)
        direction = (end - start) / length
        yaw = float(np.arctan2(direction[1], direction[0]))
        s = rng.uniform(0, spacing[0])
        while s < length:
            x, y = start + s * direction
            if rng.random() < trees:
                self.tree(x, y, rng)
            else:   # kiosk, bus shelter, hedge, utility cabinet
                size = [(2.0, 1.4, 2.5), (4.0, 1.4, 2.6), (5.0, 1.0, 1.3), (1.0, 0.6, 1.4)][rng.integers(4)]
                self.add(x, y, *size, yaw=yaw)
            s += rng.uniform(*spacing)

    def blocks(self, corner, far, rng, gap=4.0, heights=(8.0, 30.0)):
        """One or two buildings in each quadrant of a crossing, from ``corner`` to at most ``far`` metres
        out along both axes."""
        for sx in (-1, 1):
            for sy in (-1, 1):
                x0, y0 = corner, corner
                x1, y1 = rng.uniform(0.6 * far, far), rng.uniform(0.6 * far, far)
                if rng.random() < 0.5:      # split along x into two buildings
                    cut = rng.uniform(x0 + 0.3 * (x1 - x0), x0 + 0.7 * (x1 - x0))
                    spans = [(x0, cut - gap / 2), (cut + gap / 2, x1)]
                else:
                    spans = [(x0, x1)]
                for a, b in spans:
                    self.add(sx * (a + b) / 2, sy * (y0 + y1) / 2, b - a, y1 - y0, rng.uniform(*heights),
                             kind="building")


def _intersection_layout(rng) -> _Statics:
    statics = _Statics()
    statics.blocks(corner=11.0, far=55.0, rng=rng)
    for sx in (-1, 1):
        for sy in (-1, 1):
            statics.furniture_along((sx * 9.6, sy * 17.0), (sx * 9.6, sy * 100.0), rng)
            statics.furniture_along((sx * 17.0, sy * 9.6), (sx * 100.0, sy * 9.6), rng)
    return statics


def _roundabout_layout(rng) -> _Statics:
    statics = _Statics()
    statics.add(0.0, 0.0, 22.0, 22.0, 1.5, yaw=np.pi / 4, kind="vegetation")      # planted central island
    statics.add(0.0, 0.0, 3.0, 3.0, rng.uniform(5.0, 9.0), kind="building")        # a monument on it
    statics.blocks(corner=32.0, far=80.0, rng=rng)
    for sign in (-1, 1):
        for side in (-1, 1):
            statics.furniture_along((side * 7.0, sign * 46.0), (side * 7.0, sign * 165.0), rng)
            statics.furniture_along((sign * 46.0, side * 7.0), (sign * 165.0, side * 7.0), rng)
    return statics


def _highway_layout(rng, length: float, lanes: int) -> _Statics:
    statics = _Statics()
    outer = -(lanes - 1) * 4.0 - 2.0        # the far edge of the road (internal y)
    for y in (5.5, outer - 3.5):
        x = rng.uniform(0, 20)
        while x < length:
            if rng.random() < 0.25:        # a noise barrier segment
                barrier = rng.uniform(20, 60)
                statics.add(x + barrier / 2, y, barrier, 0.4, 3.5, kind="building")
                x += barrier
            else:
                statics.tree(x, y, rng)
            x += rng.uniform(15, 40)
    return statics


def _merge_layout(rng) -> _Statics:
    statics = _Statics()
    # A noise barrier between the main road and the on-ramp hides merging traffic (a classic blind spot).
    cut = rng.uniform(50, 90)
    statics.add(cut / 2, -10.25, cut - 2, 0.4, 3.5, kind="building")
    statics.add((cut + 145) / 2, -10.25, 145 - cut - 2, 0.4, 3.5, kind="building")
    statics.furniture_along((0.0, 5.5), (600.0, 5.5), rng, spacing=(15.0, 40.0), trees=0.7)
    statics.furniture_along((0.0, -20.0), (150.0, -20.0), rng, spacing=(15.0, 40.0), trees=0.7)
    return statics


# ------------------------------------------------------------------------------------------ pedestrians

@dataclass(frozen=True)
class _Sidewalks:
    """A walking network: node positions (internal frame), undirected edges, and which edges are crosswalks."""

    nodes: np.ndarray
    edges: list[tuple[int, int]]
    crosswalks: frozenset

    def neighbours(self, node: int) -> list[int]:
        return [b if a == node else a for a, b in self.edges if node in (a, b)]

    def is_crosswalk(self, a: int, b: int) -> bool:
        return (min(a, b), max(a, b)) in self.crosswalks


def _intersection_sidewalks() -> _Sidewalks:
    """Sidewalks 6.5 m off the road axes (the lanes span 4 m each side), crosswalks 13.5 m from the centre,
    just outside the junction, joined around each corner."""
    nodes, edges, crossings = [], [], set()
    index = {}
    for sx in (-1, 1):
        for sy in (-1, 1):
            for name, xy in (("far_v", (6.5 * sx, 95.0 * sy)), ("cross_v", (6.5 * sx, 13.5 * sy)),
                             ("corner", (7.5 * sx, 7.5 * sy)), ("cross_h", (13.5 * sx, 6.5 * sy)),
                             ("far_h", (95.0 * sx, 6.5 * sy))):
                index[name, sx, sy] = len(nodes)
                nodes.append(xy)
            chain = [index[n, sx, sy] for n in ("far_v", "cross_v", "corner", "cross_h", "far_h")]
            edges += list(zip(chain[:-1], chain[1:], strict=True))
    for s in (-1, 1):
        for pair in ((index["cross_v", -1, s], index["cross_v", 1, s]),
                     (index["cross_h", s, -1], index["cross_h", s, 1])):
            edges.append(pair)
            crossings.add((min(pair), max(pair)))
    return _Sidewalks(np.array(nodes, dtype=float), edges, frozenset(crossings))


class _Pedestrians:
    """Walkers on a :class:`_Sidewalks` network: along sidewalks at their own pace, turning at random at
    junctions and at the ends; a crosswalk is entered only when no vehicle is on it or due within
    ``gap`` seconds, and while on it the walker is an obstacle in highway-env's road."""

    CROSSWALK_HALF_WIDTH = 1.5
    ROAD_HALF_WIDTH = 5.0

    def __init__(self, network: _Sidewalks, count: int, rng: np.random.Generator, road, gap: float = 4.0):
        self.network, self.road, self.rng, self.gap = network, road, rng, gap
        sidewalk_edges = [e for e in network.edges if not network.is_crosswalk(*e)]
        chosen = rng.integers(len(sidewalk_edges), size=count)
        self.source = np.empty(count, dtype=int)
        self.target = np.empty(count, dtype=int)
        self.position = np.empty((count, 2))
        for i, edge in enumerate(chosen):
            a, b = sidewalk_edges[edge] if rng.random() < 0.5 else sidewalk_edges[edge][::-1]
            self.source[i], self.target[i] = a, b
            self.position[i] = network.nodes[a] + rng.uniform(0, 1) * (network.nodes[b] - network.nodes[a])
        self.speed = rng.uniform(1.1, 1.6, count)
        self.waiting = np.zeros(count, dtype=bool)
        self.obstacles: dict[int, Obstacle] = {}

    @property
    def heading(self) -> np.ndarray:
        delta = self.network.nodes[self.target] - self.network.nodes[self.source]
        return np.arctan2(delta[:, 1], delta[:, 0])

    def boxes(self) -> np.ndarray:
        length, width, height = PEDESTRIAN_SIZE
        n = len(self.position)
        return np.column_stack([self.position, np.full(n, height / 2), np.full(n, length), np.full(n, width),
                                np.full(n, height), self.heading])

    def step(self, dt: float, vehicle_xy: np.ndarray, vehicle_velocity: np.ndarray) -> None:
        for i in range(len(self.position)):
            if self.waiting[i]:
                if not self._clear(self.source[i], self.target[i], vehicle_xy, vehicle_velocity):
                    continue
                self.waiting[i] = False
                self._enter_road(i)
            self._walk(i, self.speed[i] * dt, vehicle_xy, vehicle_velocity)
            if i in self.obstacles:
                self.obstacles[i].position = np.array([self.position[i, 0], -self.position[i, 1]])

    def _walk(self, i: int, distance: float, vehicle_xy, vehicle_velocity) -> None:
        nodes = self.network.nodes
        while distance > 0:
            to_target = nodes[self.target[i]] - self.position[i]
            remaining = float(np.hypot(*to_target))
            if distance < remaining:
                self.position[i] += to_target * (distance / remaining)
                return
            self.position[i] = nodes[self.target[i]]
            distance -= remaining
            if i in self.obstacles:
                self.road.objects.remove(self.obstacles.pop(i))
            options = self.network.neighbours(self.target[i])
            forward = [n for n in options if n != self.source[i]] or options
            self.source[i], self.target[i] = self.target[i], forward[self.rng.integers(len(forward))]
            if self.network.is_crosswalk(self.source[i], self.target[i]):
                if not self._clear(self.source[i], self.target[i], vehicle_xy, vehicle_velocity):
                    self.waiting[i] = True
                    return
                self._enter_road(i)

    def _enter_road(self, i: int) -> None:
        obstacle = Obstacle(self.road, [self.position[i, 0], -self.position[i, 1]])
        obstacle.check_collisions = False
        self.road.objects.append(obstacle)
        self.obstacles[i] = obstacle

    def _clear(self, a: int, b: int, vehicle_xy: np.ndarray, vehicle_velocity: np.ndarray) -> bool:
        """No vehicle on the crosswalk from node ``a`` to ``b``, and none due there within ``gap`` seconds."""
        if len(vehicle_xy) == 0:
            return True
        start, end = self.network.nodes[a], self.network.nodes[b]
        across = (end - start) / np.linalg.norm(end - start)
        along = np.array([-across[1], across[0]])        # the road's direction at the crosswalk
        offset = vehicle_xy - (start + end) / 2
        u, w = offset @ across, offset @ along
        closing = -(vehicle_velocity @ along) * np.sign(w)
        on_road = np.abs(u) <= self.ROAD_HALF_WIDTH
        on_crossing = np.abs(w) <= self.CROSSWALK_HALF_WIDTH + 4.0
        due = (closing > 0.1) & ((np.abs(w) - 4.0) / np.maximum(closing, 0.1) < self.gap) & (np.abs(w) < 60)
        return not np.any(on_road & (on_crossing | due))


# ------------------------------------------------------------------------------------------- scenarios

@dataclass(frozen=True)
class _Scenario:
    """A highway-env scenario, the static layout added to it (built from the env and a generator), its
    sidewalk network if it has one, and how many pedestrians walk there by default."""

    env_id: str
    layout: Callable[[object, np.random.Generator], _Statics]
    sidewalks: Callable[[], _Sidewalks] | None = None
    pedestrians: int = 0


def _highway_env_layout(env, rng) -> _Statics:
    length = float(env.road.network.get_lane(("0", "1", 0)).length)
    return _highway_layout(rng, length, env.config["lanes_count"])


SCENARIOS: dict[str, _Scenario] = {
    "intersection": _Scenario("intersection-v0", lambda env, rng: _intersection_layout(rng),
                              _intersection_sidewalks, pedestrians=12),
    "highway": _Scenario("highway-v0", _highway_env_layout),
    "roundabout": _Scenario("roundabout-v0", lambda env, rng: _roundabout_layout(rng)),
    "merge": _Scenario("merge-v0", lambda env, rng: _merge_layout(rng)),
}
_DRIVERS = {name: _driver_class(f"{name.capitalize()}Driver") for name in SCENARIOS}


def _check_int(value, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


class HighwaySource:
    """Frames of a highway-env ``scenario`` (one of :data:`SCENARIOS`) at ``frame_rate`` Hz, with ``n_cavs``
    LiDAR-carrying vehicles. ``lidar`` defaults to the 32-channel preset; ``episode_frames`` bounds an
    episode (None: no end); ``n_pedestrians`` overrides the scenario's default (only the intersection has
    sidewalks); ``substeps`` simulation steps run per frame; ``env_config`` is merged into highway-env's
    configuration (e.g. ``{"vehicles_count": 20}``). Follows the :class:`FrameSource` protocol."""

    def __init__(self, scenario: str = "intersection", n_cavs: int = 4, seed: int | None = 0,
                 lidar: LidarSimulator | None = None, frame_rate: int = 10, episode_frames: int | None = None,
                 n_pedestrians: int | None = None, substeps: int = 1, env_config: dict | None = None):
        if scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {sorted(SCENARIOS)}, got {scenario!r}")
        self.scenario = scenario
        self.n_cavs = _check_int(n_cavs, "n_cavs", 1)
        self.substeps = _check_int(substeps, "substeps", 1)
        if episode_frames is not None:
            episode_frames = _check_int(episode_frames, "episode_frames", 1)
        self.episode_frames = episode_frames
        frame_rate = _check_int(frame_rate, "frame_rate", 1)   # highway-env needs an integer rate
        self.frame_rate = frame_rate
        spec = SCENARIOS[scenario]
        pedestrians = spec.pedestrians if n_pedestrians is None else _check_int(n_pedestrians, "n_pedestrians", 0)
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
        config = {**(env_config or {}),
                  "simulation_frequency": frame_rate * self.substeps,
                  "other_vehicles_type": f"{__name__}.{_DRIVERS[scenario].__name__}"}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.env = gym.make(spec.env_id, config=config, render_mode=None).unwrapped
        self._seeds = np.random.SeedSequence(None if seed is None else _check_int(seed, "seed", 0))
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
            self._seeds = np.random.SeedSequence(_check_int(seed, "seed", 0))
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
            self._pedestrians = _Pedestrians(spec.sidewalks(), self.n_pedestrians, np.random.default_rng(walk_seed),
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
        road, driver = self.env.road, _DRIVERS[self.scenario]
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
        rows = np.array([row for _, row in present], dtype=int)
        poses = self._cav_poses(object_boxes[rows]) if len(rows) else np.zeros((0, 4, 4))
        all_boxes = np.vstack([object_boxes, self.static_boxes])
        reflectivity = np.r_[np.where(classes == VEHICLE, REFLECTIVITY["vehicle"], REFLECTIVITY["pedestrian"]),
                             self._static_reflectivity]
        near = self._near_sensors(all_boxes, poses)
        scans = self.lidar.scan_many(poses, all_boxes[near], own_boxes=np.searchsorted(near, rows),
                                     reflectivity=reflectivity[near], rng=self._noise)
        num_points = np.zeros((len(object_boxes), len(present)), dtype=np.int64)
        for column, scan in enumerate(scans):
            counts = np.zeros(len(all_boxes), dtype=np.int64)
            counts[near] = scan.counts(len(near))
            num_points[:, column] = counts[: len(object_boxes)]
        cavs = {}
        for (name, row), pose, scan in zip(present, poses, scans, strict=True):
            cavs[name] = CAV(name, pose, scan.points, speed=float(vehicles[row].speed), object_id=int(ids[row]))
        objects = Objects(object_boxes, classes, ids, num_points)
        return Frame(self._frame_index / self.frame_rate, cavs, objects)

    def _cav_poses(self, boxes: np.ndarray) -> np.ndarray:
        """LiDAR poses: above each CAV's box centre at the mount height, or just above a taller roof."""
        height = np.maximum(self.lidar.mount_height, boxes[:, 5] + 0.2)
        return pose_matrix(boxes[:, 0], boxes[:, 1], height, yaw=boxes[:, 6])

    def _near_sensors(self, boxes: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """Sorted indices of the boxes that any sensor could reach (centre within range plus the box's reach)."""
        if len(poses) == 0:
            return np.zeros(0, dtype=np.int64)
        reach = self.lidar.max_range + 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
        gap = np.linalg.norm(boxes[None, :, :2] - poses[:, None, :2, 3], axis=2)
        return np.flatnonzero(np.any(gap <= reach, axis=0))
