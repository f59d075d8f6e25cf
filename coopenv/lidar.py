"""A spinning 3D LiDAR cast against boxes over a flat ground plane, on Intel Embree (``embreex``).

The simulator fires ``channels`` beams, evenly spaced over ``vertical_fov``, at ``azimuth_steps`` evenly
spaced headings (counter-clockwise from the sensor's x axis). Boxes ``(x, y, z, l, w, h, yaw)`` in the world
frame become 12 triangles each in one Embree scene; the ground ``z = 0`` is intersected analytically and
passed to Embree as each ray's far limit, so Embree only looks for boxes nearer than the ground. Rays that
end on the ground before any box could be reached are settled without Embree (see
``LidarSimulator._rays_to_trace``). All sensors of a frame are cast in one call against one scene.

Per return: Gaussian range noise, a random drop-out of rays (drawn before casting, as CARLA does), and an
intensity ``reflectivity * |cos(incidence)| * exp(-attenuation * range)`` (CARLA's atmospheric
attenuation, plus Lambertian fall-off). Returns on the sensor's own vehicle are removed, as a real car's
roof blocks them and OpenCOOD crops them. Each point carries the index of the box it lies on (``-1``: the
ground), from which sources fill ``Objects.num_points``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from embreex import rtcore, rtcore_scene
from embreex.mesh_construction import TriangleMesh

from perception.utils.geometry import as_pose, pose_matrix
from perception.utils.validation import as_float_array, integer

__all__ = ["LidarSimulator", "LidarScan", "PRESETS", "box_triangles"]

GROUND = -1

# Presets: "16" a Velodyne VLP-16 (+-15 deg, 100 m, 0.2 deg steps); "32" the CARLA LiDAR OPV2V was recorded
# with (OpenCDA: 32 channels, +2 / -25 deg, 120 m, 1M points/s at 20 Hz, 30% general drop-off: about
# 35k returns a sweep, which 32 x 1024 rays match); "64" a Velodyne HDL-64E as in KITTI (+2 / -24.9 deg,
# 120 m, about 0.18 deg steps).
PRESETS: dict[str, dict] = {
    "16": dict(channels=16, azimuth_steps=1800, vertical_fov=(-15.0, 15.0), max_range=100.0),
    "32": dict(channels=32, azimuth_steps=1024, vertical_fov=(-25.0, 2.0), max_range=120.0),
    "64": dict(channels=64, azimuth_steps=2048, vertical_fov=(-24.9, 2.0), max_range=120.0),
}

# Corner order: bottom face counter-clockwise from front-left (+x +y), then the top face in the same order.
_CORNER_SIGNS = np.array([[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1],
                          [1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1]], dtype=np.float64) / 2.0
_FACES = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7],      # bottom, top
                   [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5],      # left (+y), back (-x)
                   [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])     # right (-y), front (+x)
_TRIANGLES_PER_BOX = len(_FACES)


@dataclass(frozen=True, eq=False)
class LidarScan:
    """One sensor's sweep: ``points`` (N, 4) float32 x, y, z, intensity in the sensor frame, and ``hit``
    (N,) int64, the index of the box each point lies on (``-1`` for the ground)."""

    points: np.ndarray
    hit: np.ndarray

    def counts(self, n_boxes: int) -> np.ndarray:
        """(n_boxes,) number of points on each box."""
        on_box = self.hit[self.hit >= 0]
        return np.bincount(on_box, minlength=n_boxes)[:n_boxes]


def box_triangles(boxes: np.ndarray) -> np.ndarray:
    """(M * 12, 3, 3) triangles of ``(M, 7)`` boxes, 12 per box in box order, outward-facing."""
    boxes = np.asarray(boxes, dtype=np.float64)
    cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    local = _CORNER_SIGNS[None] * boxes[:, None, 3:6]                     # (M, 8, 3)
    corners = np.empty_like(local)
    corners[..., 0] = boxes[:, None, 0] + cos[:, None] * local[..., 0] - sin[:, None] * local[..., 1]
    corners[..., 1] = boxes[:, None, 1] + sin[:, None] * local[..., 0] + cos[:, None] * local[..., 1]
    corners[..., 2] = boxes[:, None, 2] + local[..., 2]
    return corners[:, _FACES].reshape(-1, 3, 3)


def _positive(value, name: str, allow_zero: bool = False) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a number, got {value!r}") from error
    if not np.isfinite(number) or number < 0 or (number == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {value!r}")
    return number


def _fraction(value, name: str) -> float:
    number = _positive(value, name, allow_zero=True)
    if number > 1:
        raise ValueError(f"{name} must be in [0, 1], got {value!r}")
    return number


class LidarSimulator:
    """A rotating multi-beam LiDAR. ``channels`` beams evenly spaced over ``vertical_fov`` (degrees,
    lowest, highest), ``azimuth_steps`` headings per sweep, returns up to ``max_range`` metres, mounted
    ``mount_height`` metres above the ground (used by :meth:`mount`). ``seed`` seeds the noise and drop-out
    generator used when :meth:`scan` gets no ``rng``."""

    def __init__(self, channels: int, azimuth_steps: int, *, vertical_fov: tuple[float, float] = (-25.0, 2.0),
                 max_range: float = 120.0, mount_height: float = 1.9, range_noise: float = 0.02,
                 dropout: float = 0.0, attenuation: float = 0.004, ground_reflectivity: float = 0.3,
                 box_reflectivity: float = 0.6, seed: int | None = 0):
        self.channels = integer(channels, "channels", 1)
        self.azimuth_steps = integer(azimuth_steps, "azimuth_steps", 1)
        try:
            low, high = (float(v) for v in vertical_fov)
        except (TypeError, ValueError) as error:
            raise ValueError(f"vertical_fov must be (lowest, highest) in degrees, got {vertical_fov!r}") from error
        if not (np.isfinite(low) and np.isfinite(high) and -90 < low <= high < 90):
            raise ValueError(f"vertical_fov must satisfy -90 < lowest <= highest < 90, got {vertical_fov!r}")
        if self.channels > 1 and low == high:
            raise ValueError(f"vertical_fov must span an angle for {self.channels} channels, got {vertical_fov!r}")
        self.vertical_fov = (low, high)
        self.max_range = _positive(max_range, "max_range")
        self.mount_height = _positive(mount_height, "mount_height", allow_zero=True)
        self.range_noise = _positive(range_noise, "range_noise", allow_zero=True)
        self.dropout = _fraction(dropout, "dropout")
        if self.dropout == 1:
            raise ValueError(f"dropout must be below 1, got {dropout!r}")
        self.attenuation = _positive(attenuation, "attenuation", allow_zero=True)
        self.ground_reflectivity = _fraction(ground_reflectivity, "ground_reflectivity")
        self.box_reflectivity = _fraction(box_reflectivity, "box_reflectivity")
        self.seed = seed
        self.rng = np.random.default_rng(seed)

        elevation = np.radians(np.linspace(low, high, self.channels))
        azimuth = np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)
        elevation, azimuth = np.meshgrid(elevation, azimuth, indexing="ij")
        directions = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                               np.sin(elevation)], axis=-1).reshape(-1, 3)
        self.directions = directions.astype(np.float32)       # (rays, 3), sensor frame, channel-major
        self.directions.setflags(write=False)
        self._directions_by_axis = np.ascontiguousarray(self.directions.T)   # (3, rays)
        self._tiled = np.zeros((0, 4), np.float32)
        self._own_cache: dict[tuple, np.ndarray] = {}
        sectors = min(64, self.azimuth_steps)                     # azimuth sectors for settling rays early
        self._sector_centres = (np.arange(sectors) + 0.5) * (2 * np.pi / sectors)
        self._ray_sector = np.tile(np.arange(self.azimuth_steps) * sectors // self.azimuth_steps, self.channels)

    @classmethod
    def preset(cls, name: str, **overrides) -> LidarSimulator:
        """A simulator from :data:`PRESETS` (``"16"``, ``"32"``, ``"64"``); keyword arguments override it."""
        if str(name) not in PRESETS:
            raise ValueError(f"name must be one of {sorted(PRESETS)}, got {name!r}")
        return cls(**{**PRESETS[str(name)], **overrides})

    @property
    def rays(self) -> int:
        """Rays per sweep: ``channels * azimuth_steps``."""
        return self.channels * self.azimuth_steps

    def __repr__(self) -> str:
        return (f"LidarSimulator(channels={self.channels}, azimuth_steps={self.azimuth_steps}, "
                f"vertical_fov={self.vertical_fov}, max_range={self.max_range}, mount_height={self.mount_height},"
                f" range_noise={self.range_noise}, dropout={self.dropout}, seed={self.seed})")

    def mount(self, x, y, yaw) -> np.ndarray:
        """``world_from_sensor`` poses ``(..., 4, 4)`` of sensors ``mount_height`` above ground points
        ``(x, y)`` facing ``yaw`` (radians); arguments broadcast."""
        return pose_matrix(x, y, self.mount_height, yaw=yaw)

    def scan(self, sensor_pose, boxes, own_box: int | None = None, reflectivity=None,
             rng: np.random.Generator | None = None) -> np.ndarray:
        """Points ``(N, 4)`` float32 (x, y, z, intensity) in the sensor frame of one sweep from
        ``sensor_pose`` (4x4 ``world_from_sensor``) against ``boxes`` (M, 7) in the world frame; returns on
        ``boxes[own_box]`` (the sensor's own vehicle) are removed."""
        pose = as_pose(sensor_pose, "sensor_pose")
        if pose.ndim != 2:
            raise ValueError(f"sensor_pose must have shape (4, 4), got {pose.shape}; use scan_many for several")
        return self.scan_many(pose[None], boxes, [own_box], reflectivity, rng)[0].points

    def scan_many(self, sensor_poses, boxes, own_boxes=None, reflectivity=None,
                  rng: np.random.Generator | None = None) -> list[LidarScan]:
        """One :class:`LidarScan` per pose of ``sensor_poses`` (K, 4, 4), all cast in one Embree call.
        ``own_boxes`` (K,) gives each sensor's own box index (None or -1: none); ``reflectivity`` (M,) the
        boxes' reflectivities in [0, 1] (default ``box_reflectivity``); ``rng`` the generator for noise and
        drop-out (default the simulator's own)."""
        poses = as_pose(sensor_poses, "sensor_poses")
        if poses.ndim != 3:
            raise ValueError(f"sensor_poses must have shape (K, 4, 4), got {poses.shape}")
        boxes = as_float_array(boxes, "boxes", (7,))
        if boxes.ndim != 2:
            raise ValueError(f"boxes must have shape (M, 7), got {boxes.shape}")
        if np.any(boxes[:, 3:6] < 0):
            raise ValueError("boxes has negative sizes")
        own = self._own_boxes(own_boxes, len(poses), len(boxes))
        box_reflectivity = self._reflectivity(reflectivity, len(boxes))
        self._check_outside_own_box(poses, boxes, own)
        rng = self.rng if rng is None else rng
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy Generator, got {type(rng).__name__}")
        return self._cast(poses, boxes, own, box_reflectivity, rng)

    def _own_boxes(self, own_boxes, n_poses: int, n_boxes: int) -> np.ndarray:
        if own_boxes is None:
            return np.full(n_poses, GROUND - 1, dtype=np.int64)
        values = [GROUND - 1 if b is None or b == -1 else b for b in own_boxes]
        if len(values) != n_poses:
            raise ValueError(f"own_boxes must have one entry per sensor pose ({n_poses}), got {len(values)}")
        own = np.asarray(values)
        if own.dtype.kind not in "iu" and len(own):
            raise ValueError(f"own_boxes must hold box indices or None, got {own_boxes!r}")
        own = own.astype(np.int64)
        if np.any((own >= n_boxes) | (own < GROUND - 1)):
            raise ValueError(f"own_boxes must index boxes (0..{n_boxes - 1}) or be None, got {own_boxes!r}")
        return own

    def _reflectivity(self, reflectivity, n_boxes: int) -> np.ndarray:
        if reflectivity is None:
            return np.full(n_boxes, self.box_reflectivity)
        values = as_float_array(reflectivity, "reflectivity", (None,))
        if values.shape != (n_boxes,) or np.any((values < 0) | (values > 1)):
            raise ValueError(f"reflectivity must be ({n_boxes},) values in [0, 1], got shape {values.shape}")
        return values

    @staticmethod
    def _check_outside_own_box(poses: np.ndarray, boxes: np.ndarray, own: np.ndarray) -> None:
        """A sensor inside its own box would see only the box's inside, all of it removed: refuse."""
        has_own = own >= 0
        if not np.any(has_own):
            return
        box = boxes[own[has_own]]
        offset = poses[has_own, :3, 3] - box[:, :3]
        cos, sin = np.cos(box[:, 6]), np.sin(box[:, 6])
        along = cos * offset[:, 0] + sin * offset[:, 1]
        across = -sin * offset[:, 0] + cos * offset[:, 1]
        inside = ((np.abs(along) < box[:, 3] / 2) & (np.abs(across) < box[:, 4] / 2)
                  & (np.abs(offset[:, 2]) < box[:, 5] / 2))
        if np.any(inside):
            k = int(np.flatnonzero(has_own)[np.argmax(inside)])
            raise ValueError(f"sensor_poses[{k}] lies inside its own box {int(own[k])}: mount the sensor above it")

    def _tiled_directions(self, n_poses: int) -> np.ndarray:
        """(n_poses * rays, 4): the sensor-frame ray directions with a fourth column of ones, repeated for
        ``n_poses`` sensors (cached, as the hot path gathers from it)."""
        if len(self._tiled) != n_poses * self.rays:
            self._tiled = np.tile(np.c_[self.directions, np.ones(self.rays, np.float32)], (n_poses, 1))
        return self._tiled

    def _world_directions(self, rotations: np.ndarray) -> np.ndarray:
        """(K * rays, 3) ray directions turned by ``rotations`` (K, 3, 3), written out element-wise: a
        3-wide matrix product would go to a multi-threaded BLAS, which stalls when the cores are busy."""
        local = self._directions_by_axis
        world = np.empty((len(rotations), self.rays, 3), dtype=np.float32)
        for k, rotation in enumerate(rotations):
            for i in range(3):
                world[k, :, i] = rotation[i, 0] * local[0] + rotation[i, 1] * local[1] + rotation[i, 2] * local[2]
        return world.reshape(-1, 3)

    def _rays_to_trace(self, poses: np.ndarray, boxes: np.ndarray, own: np.ndarray,
                       limit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which rays Embree must trace, and which of the others the sensor's own box blocks.

        A ray that meets the ground (or its range) before it could reach any box but its own cannot hit
        one, so it is settled here: on the ground, unless its own box is in the way, which a cached slab
        test of that box in the sensor frame tells (the own box sits still relative to its sensor). "Could
        reach" is judged per azimuth sector: a ray of a level sensor stays in the vertical half-plane of its
        azimuth, so only boxes whose footprint circle spans that sector count, each no nearer than its centre
        distance less its half-diagonal. Casting costs Embree some 40 ns a ray even when it hits nothing,
        and on a street many of a sweep's rays end on the ground within a few metres.
        """
        n_poses, n_rays = len(poses), self.rays
        offset = boxes[None, :, :3] - poses[:, None, :3, 3]                                       # (K, M, 3)
        reach = np.linalg.norm(offset, axis=2) - 0.5 * np.linalg.norm(boxes[:, 3:6], axis=1)      # (K, M)
        level = np.abs(poses[:, 2, 2] - 1.0) < 1e-9         # sensors turned about z only
        own_ranges = {}
        for k in np.flatnonzero((own >= 0) & level):
            own_ranges[k] = self._own_box_ranges(poses[k], boxes[own[k]])
            reach[k, own[k]] = np.inf
        sectors = len(self._sector_centres)
        horizontal = np.hypot(offset[..., 0], offset[..., 1])
        footprint = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
        with np.errstate(invalid="ignore", divide="ignore"):
            half_span = np.where(horizontal > footprint, np.arcsin(np.minimum(footprint / horizontal, 1.0)), np.pi)
        azimuth = np.arctan2(offset[..., 1], offset[..., 0]) - np.arctan2(poses[:, 1, 0], poses[:, 0, 0])[:, None]
        apart = np.abs((self._sector_centres - azimuth[..., None] + np.pi) % (2 * np.pi) - np.pi)  # (K, M, S)
        spans = apart <= half_span[..., None] + np.pi / sectors
        sector_reach = np.where(spans, reach[..., None], np.inf).min(axis=1, initial=np.inf)          # (K, S)
        sector_reach[~level] = reach[~level].min(axis=1, initial=np.inf)[:, None]
        settled = limit.reshape(n_poses, n_rays) < sector_reach[:, self._ray_sector]
        blocked = np.zeros_like(settled)
        for k, own_range in own_ranges.items():
            blocked[k] = settled[k] & (own_range < limit[k * n_rays:(k + 1) * n_rays])
        return np.flatnonzero(~settled), np.flatnonzero(blocked)

    def _own_box_ranges(self, pose: np.ndarray, box: np.ndarray) -> np.ndarray:
        """(rays,) range at which each ray of a sensor at ``pose`` meets ``box`` (inf: never), cached by the
        box's place in the sensor frame."""
        offset = (box[:3] - pose[:3, 3]) @ pose[:3, :3]
        turn = box[6] - np.arctan2(pose[1, 0], pose[0, 0])
        key = tuple(np.round(np.r_[offset, box[3:6], np.cos(turn), np.sin(turn)], 6))
        cached = self._own_cache.get(key)
        if cached is None:
            cos, sin = np.cos(turn), np.sin(turn)
            d = self.directions.astype(np.float64)
            local = np.stack([cos * d[:, 0] + sin * d[:, 1], -sin * d[:, 0] + cos * d[:, 1], d[:, 2]], axis=1)
            start = -np.array([cos * offset[0] + sin * offset[1], -sin * offset[0] + cos * offset[1], offset[2]])
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (-box[3:6] / 2 - start) / local, (box[3:6] / 2 - start) / local
            near = np.nanmax(np.minimum(t1, t2), axis=1)
            far = np.nanmin(np.maximum(t1, t2), axis=1)
            cached = np.where((far >= near) & (near > 0), near, np.inf).astype(np.float32)
            if len(self._own_cache) > 64:
                self._own_cache.clear()
            self._own_cache[key] = cached
        return cached

    def _cast(self, poses: np.ndarray, boxes: np.ndarray, own: np.ndarray, box_reflectivity: np.ndarray,
              rng: np.random.Generator) -> list[LidarScan]:
        n_poses, n_rays = len(poses), self.rays
        # Work in a frame centred on the sensors so that float32 keeps millimetres far from the origin.
        centre = np.round(poses[:, :2, 3].mean(axis=0)) if n_poses else np.zeros(2)
        sensors = poses[:, :3, 3] - np.r_[centre, 0.0]                                   # (K, 3)
        origins = np.repeat(sensors.astype(np.float32), n_rays, axis=0)
        directions = self._world_directions(poses[:, :3, :3].astype(np.float32))
        height, down = origins[:, 2], directions[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            ground_range = np.where((down < 0) & (height > 0), height / -down, np.float32(np.inf))
        limit = np.minimum(ground_range, np.float32(self.max_range))
        kept = None
        if self.dropout > 0:   # drawn before casting; Embree skips rays whose far limit is below zero
            kept = rng.random(len(limit), dtype=np.float32) >= self.dropout
            limit = np.where(kept, limit, np.float32(-1))
        returned = ground_range <= self.max_range

        incidence = np.abs(down)                     # |cos(incidence)| on the ground
        distance = limit
        primitive = np.full(len(limit), GROUND, np.int32)
        if len(boxes) and len(directions):
            triangles = box_triangles(np.c_[boxes[:, :2] - centre, boxes[:, 2:]])
            traced, blocked = self._rays_to_trace(poses, boxes, own, limit)
            returned[blocked] = False
            if len(traced):
                scene = rtcore_scene.EmbreeScene(_device())
                TriangleMesh(scene, triangles.astype(np.float32))
                primitive[traced] = scene.run(origins.take(traced, axis=0), directions.take(traced, axis=0),
                                              dists=limit.take(traced))      # the triangle hit, or -1
            on_box = np.flatnonzero(primitive >= 0)
            # Range and incidence on a box from the hit triangle's plane n . x = c: the gap n . o - c of each
            # sensor to each plane is a small table, so each hit needs one gather of it and one of n.
            normal = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
            plane_offset = np.einsum("ij,ij->i", normal, triangles[:, 0])
            gap_table = np.einsum("tj,kj->tk", normal, sensors) - plane_offset[:, None]          # (T, K)
            triangle = primitive.take(on_box)
            plane_gap = gap_table.take(triangle * n_poses + on_box // n_rays)
            facing = np.sum(normal.astype(np.float32).take(triangle, axis=0) * directions.take(on_box, axis=0),
                            axis=1)
            distance = limit.copy()
            distance[on_box] = -plane_gap / np.where(facing == 0, 1e-12, facing)
            incidence[on_box] = np.abs(facing)
            returned[on_box] = triangle // _TRIANGLES_PER_BOX != own[on_box // n_rays]
        if kept is not None:
            returned &= kept

        rays = np.flatnonzero(returned)
        distance = distance.take(rays)
        hit = (primitive.take(rays) // _TRIANGLES_PER_BOX).astype(np.int64)   # floor division keeps -1: ground
        reflect = np.r_[box_reflectivity, self.ground_reflectivity].astype(np.float32).take(hit)
        intensity = np.clip(reflect * incidence.take(rays) * np.exp(np.float32(-self.attenuation) * distance), 0, 1)
        if self.range_noise > 0:
            distance = distance + rng.standard_normal(len(distance), dtype=np.float32) * np.float32(self.range_noise)
            valid = (distance > 0) & (distance <= self.max_range)
            if not np.all(valid):
                rays, distance, hit, intensity = rays[valid], distance[valid], hit[valid], intensity[valid]

        points = self._tiled_directions(n_poses).take(rays, axis=0)
        points *= distance[:, None]
        points[:, 3] = intensity
        bounds = np.searchsorted(rays, np.arange(n_poses + 1) * n_rays)
        return [LidarScan(points[a:b], hit[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


@functools.cache
def _device() -> rtcore.EmbreeDevice:
    """One Embree device for the process (creating one per scene costs time)."""
    return rtcore.EmbreeDevice()
