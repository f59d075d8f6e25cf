"""Speed of scene generation: the LiDAR simulator beside a plain numpy ray-box test, and live highway-env
frames beside highway-env's own step, each measured in the same run.

    python benchmarks/scenes.py              # full sizes
    python benchmarks/scenes.py --quick      # fewer repeats

Rows:
- LiDAR: one sweep of 32 x 1024 and of 64 x 2048 rays over a 30-box scene (cars scattered within 50 m) and
  the ground, through ``LidarSimulator.scan_many`` (scene build, cast, noise, intensity, sensor-frame
  points), beside a numpy slab test of the same rays against the same boxes (rays x boxes broadcast in
  chunks, the ground analytic). The two must agree on how many rays hit each box. Then four sensors in
  one call beside one call per sensor.
- Traffic: ``HighwaySource`` frames (intersection, 4 CAVs, 32-channel preset, 10 Hz) beside
  ``env.step`` of highway-env's intersection-v0 with 4 controlled vehicles at the same simulation rate
  (10 Hz simulation, one simulation step per step), which also builds Kinematics observations, a reward and
  infos; and beside the part of that step HighwaySource does too (the simulation and the spawn and clear hooks),
  so that the difference is what the LiDAR and the pedestrians cost.
Each row gives the median of several runs and the ratio baseline / ours. Then the read speed of OPV2V and CODD
frames (benchmarks/readers.py).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from coopenv.lidar import LidarSimulator  # noqa: E402
from coopenv.sources.highway import HighwaySource  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import readers  # noqa: E402  (dataset read speeds, benchmarks/readers.py)


def median_time(function, repeats: int, warmup: int = 2) -> tuple[float, object]:
    result = None
    for _ in range(warmup):
        result = function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def car_scene(rng: np.random.Generator, n: int = 30, spread: float = 50.0) -> np.ndarray:
    boxes = np.zeros((n, 7))
    boxes[:, :2] = rng.uniform(-spread, spread, (n, 2))
    boxes[np.hypot(boxes[:, 0], boxes[:, 1]) < 4, :2] += 8.0       # none on top of the sensor
    boxes[:, 3:6] = [4.5, 1.9, 1.6]
    boxes[:, 2] = 0.8
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n)
    return boxes


def numpy_slab(origin: np.ndarray, directions: np.ndarray, boxes: np.ndarray, max_range: float,
               chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit per ray, (range, box index or -1 for the ground, -2 for nothing), by the slab test of
    each ray against each box in its own frame."""
    cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    half = boxes[:, 3:6] / 2
    rel = origin - boxes[:, :3]
    o_local = np.stack([cos * rel[:, 0] + sin * rel[:, 1], -sin * rel[:, 0] + cos * rel[:, 1], rel[:, 2]], axis=1)
    ranges, index = [], []
    for start in range(0, len(directions), chunk):
        d = directions[start:start + chunk]
        d_local = np.stack([d[:, None, 0] * cos + d[:, None, 1] * sin, -d[:, None, 0] * sin + d[:, None, 1] * cos,
                            np.broadcast_to(d[:, None, 2], (len(d), len(boxes)))], axis=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - o_local) / d_local
            t2 = (half - o_local) / d_local
        near = np.nanmax(np.minimum(t1, t2), axis=2)
        far = np.nanmin(np.maximum(t1, t2), axis=2)
        hit = (far >= np.maximum(near, 0)) & (near > 0)
        t_box = np.where(hit, near, np.inf)
        best = np.argmin(t_box, axis=1)
        t_best = t_box[np.arange(len(d)), best]
        with np.errstate(divide="ignore"):
            t_ground = np.where(d[:, 2] < 0, origin[2] / -d[:, 2], np.inf)
        t = np.minimum(t_best, t_ground)
        which = np.where(t_best <= t_ground, best, -1)
        which = np.where(t <= max_range, which, -2)
        ranges.append(t)
        index.append(which)
    return np.concatenate(ranges), np.concatenate(index)


def lidar_rows(repeats: int) -> tuple[list[str], list[str]]:
    """The LiDAR rows, and the sweeps whose hits per box disagree with the numpy slab test."""
    rows, disagreements = [], []
    rng = np.random.default_rng(0)
    boxes = car_scene(rng)
    for preset in ("32", "64"):
        lidar = LidarSimulator.preset(preset, range_noise=0.0)
        pose = lidar.mount(0.0, 0.0, 0.0)
        ours, scan = median_time(lambda lidar=lidar, pose=pose: lidar.scan_many(pose[None], boxes)[0], repeats)
        directions = lidar.directions.astype(np.float64)
        base, (_, index) = median_time(
            lambda d=directions, lidar=lidar: numpy_slab(np.array([0, 0, lidar.mount_height]), d, boxes,
                                                         lidar.max_range), max(2, repeats // 10), warmup=0)
        baseline_box_hits = np.bincount(index[index >= 0], minlength=len(boxes))
        agree = np.array_equal(baseline_box_hits, scan.counts(len(boxes)))
        if not agree:
            disagreements.append(f"{preset}-channel sweep: hits per box differ from the numpy slab test")
        rays = lidar.rays
        rows.append(f"| LiDAR sweep {lidar.channels} x {lidar.azimuth_steps}, 30 boxes | {ours * 1e3:.2f} ms "
                    f"({rays / ours / 1e6:.1f} M rays/s) | numpy slab test: {base * 1e3:.1f} ms "
                    f"({rays / base / 1e6:.2f} M rays/s) | {base / ours:.0f}x | hits per box agree: {agree} |")
    lidar = LidarSimulator.preset("32")
    poses = lidar.mount(np.array([0.0, 12.0, -15.0, 4.0]), np.array([0.0, 3.0, -2.0, 20.0]), np.zeros(4))
    ours, _ = median_time(lambda: lidar.scan_many(poses, boxes), repeats)
    base, _ = median_time(lambda: [lidar.scan_many(pose[None], boxes) for pose in poses], repeats)
    rows.append(f"| LiDAR, 4 sensors of 32 x 1024 in one call | {ours * 1e3:.2f} ms "
                f"({4 * lidar.rays / ours / 1e6:.1f} M rays/s) | one call per sensor: {base * 1e3:.2f} ms | "
                f"{base / ours:.2f}x | one Embree scene for all sensors |")
    return rows, disagreements


def highway_env_step_time(frames: int, simulation_only: bool = False) -> float:
    """Median ``env.step`` of intersection-v0 with 4 controlled vehicles at 10 Hz simulation and policy (its
    simulation, Kinematics observations, reward and info); with ``simulation_only``, the part of it that
    ``HighwaySource.step`` does before its LiDAR: the simulation (``_simulate``: the controlled vehicles' actions,
    ``road.act``, ``road.step``) and the scenario's clear and spawn hooks."""
    import gymnasium as gym

    config = {"simulation_frequency": 10, "policy_frequency": 10, "controlled_vehicles": 4,
              "action": {"type": "MultiAgentAction", "action_config": {"type": "DiscreteMetaAction"}},
              "observation": {"type": "MultiAgentObservation", "observation_config": {"type": "Kinematics"}}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("intersection-v0", config=config)
        env.reset(seed=0)
        env.action_space.seed(0)
        core = env.unwrapped
        times = []
        for i in range(frames):
            action = env.action_space.sample()
            start = time.perf_counter()
            if simulation_only:
                core._simulate(action)
                core._clear_vehicles()
                core._spawn_vehicle(spawn_probability=core.config["spawn_probability"])
                terminated = truncated = False
            else:
                _, _, terminated, truncated, _ = env.step(action)
            times.append(time.perf_counter() - start)
            if terminated or truncated:
                env.reset(seed=i + 1)
    return statistics.median(times)


def traffic_rows(frames: int) -> list[str]:
    source = HighwaySource("intersection", n_cavs=4, seed=0, lidar=LidarSimulator.preset("32"))
    source.reset()
    for _ in range(10):
        source.step()
    times, vehicles, points = [], [], []
    for _ in range(frames):
        start = time.perf_counter()
        frame = source.step()
        times.append(time.perf_counter() - start)
        vehicles.append(len(source.env.road.vehicles))
        points.append(sum(len(cav.points) for cav in frame.cavs.values()))
    ours = statistics.median(times)
    base = highway_env_step_time(frames)
    simulation = highway_env_step_time(frames, simulation_only=True)
    scene = (f"({statistics.median(vehicles):.0f} vehicles, 12 pedestrians, {len(source.static_boxes)} static boxes, "
             f"{statistics.median(points) / 1e3:.0f}k points)")
    return [f"| HighwaySource intersection, 4 CAVs, 32-channel, 10 Hz {scene}: traffic, pedestrians and 4 LiDAR sweeps "
            f"| {ours * 1e3:.1f} ms ({1 / ours:.1f} frames/s) | highway-env intersection-v0 env.step, 4 controlled, "
            f"10 Hz (simulation, Kinematics observations, reward, info): {base * 1e3:.1f} ms ({1 / base:.1f} steps/s) "
            f"| {base / ours:.2f}x | ours / highway-env = {ours / base:.2f} |",
            f"| the same | {ours * 1e3:.1f} ms | highway-env's simulation alone, the work HighwaySource does before "
            f"its LiDAR (`_simulate`, clear and spawn hooks; no observation or reward): {simulation * 1e3:.1f} ms "
            f"| {simulation / ours:.2f}x | ours - simulation = {1e3 * (ours - simulation):.1f} ms (pedestrians, LiDAR, "
            f"frame) |"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    args = parser.parse_args()
    repeats, frames = (10, 60) if args.quick else (40, 200)
    rows, disagreements = lidar_rows(repeats)
    rows += traffic_rows(frames)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"Scene benchmarks ({os.cpu_count()} CPUs, load average {load:.2f}; medians):\n")
    print("| what | ours | baseline (same run) | baseline / ours | note |")
    print("| --- | --- | --- | --- | --- |")
    for row in rows:
        print(row)
    print()
    readers.main(["--repeats", "2"] if args.quick else [])
    if disagreements:
        raise SystemExit("disagreement with the baseline: " + "; ".join(disagreements))


if __name__ == "__main__":
    main()
