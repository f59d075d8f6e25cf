"""Read speed of the OPV2V and CODD readers beside the bare libraries, measured in the same run.

    python benchmarks/readers.py               # 4 CAVs x 30k points (OPV2V), 10 vehicles x 50k points (CODD)
    python benchmarks/readers.py --frames 5 --repeats 1

Synthetic recordings are written to a temp folder first (not timed). OPV2V: frames of 4 CAVs with 30,000
points and 30 objects each, in each PCD encoding; the baseline reads the same files with plain
``pypcd4.PointCloud.from_path(...).numpy()`` and ``yaml.safe_load`` and converts nothing (a last column
repeats it with PyYAML's C safe loader, which the reader uses). CODD: one snippet
like the official release (float16 clouds zero-padded to 50,000 points, 10 vehicles, 5 pedestrians, gzip
level 9); the baseline is raw h5py slicing of the four datasets for a frame. Ours builds complete
:class:`~perception.datasets.scene.Frame` objects (frame conversion, padding and NaN removal, union of objects,
point counts per box). Each row gives the median of several passes over all frames.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import yaml
from pypcd4 import PointCloud

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.datasets.codd import CODD  # noqa: E402
from perception.datasets.opv2v import OPV2V, write_frame  # noqa: E402
from perception.datasets.scene import CAV, Frame, Objects  # noqa: E402
from perception.utils.geometry import pose_matrix  # noqa: E402


def median_rate(function, count: int, repeats: int) -> float:
    """Frames per second: ``count`` frames read by ``function()``, median over ``repeats`` passes."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return count / statistics.median(times)


def opv2v_frame(rng: np.random.Generator, step: int, cavs: int, points: int, objects: int) -> Frame:
    boxes = np.column_stack([rng.uniform(-60, 60, (objects, 2)), np.full(objects, 0.8),
                             np.tile([4.2, 1.9, 1.6], (objects, 1)), rng.uniform(-np.pi, np.pi, objects)])
    frame_cavs = {}
    for i in range(cavs):
        cloud = np.column_stack([rng.uniform(-80, 80, (points, 2)), rng.uniform(-2, 1, points),
                                 rng.uniform(0, 1, points)]).astype(np.float32)
        frame_cavs[str(100 + i)] = CAV(str(100 + i), pose_matrix(*boxes[i, :2], 1.8, yaw=boxes[i, 6]), cloud,
                                       speed=8.0, object_id=100 + i)
    num_points = rng.integers(0, 50, (objects, cavs))
    num_points[np.arange(cavs), np.arange(cavs)] = 0
    return Frame(step / 10, frame_cavs, Objects(boxes, np.zeros(objects), 100 + np.arange(objects), num_points))


def bench_opv2v(root: Path, frames: int, repeats: int, points: int, encodings: list[str]) -> list[tuple]:
    rng = np.random.default_rng(0)
    made = [opv2v_frame(rng, step, 4, points, 30) for step in range(frames)]
    rows = []
    for encoding in encodings:
        scenario = root / f"opv2v_{encoding}"
        for frame in made:
            write_frame(frame, scenario, encoding=encoding)
        dataset = OPV2V(scenario)
        files = [(p, p.with_suffix(".yaml")) for p in sorted(scenario.rglob("*.pcd"))]

        def ours(dataset=dataset):
            for frame in dataset:
                assert len(frame.cavs) == 4

        def baseline(files=files, loader=yaml.SafeLoader):
            for pcd, metadata in files:
                PointCloud.from_path(pcd).numpy()
                with open(metadata) as handle:
                    yaml.load(handle, Loader=loader)  # yaml.safe_load with the default loader

        def baseline_c(files=files):
            baseline(files, getattr(yaml, "CSafeLoader", yaml.SafeLoader))

        rows.append((f"OPV2V, {encoding}", f"4 CAVs x {points:,} points", median_rate(ours, frames, repeats),
                     median_rate(baseline, frames, repeats), f"{median_rate(baseline_c, frames, repeats):.1f}"))
    return rows


def bench_codd(root: Path, frames: int, repeats: int, vehicles: int = 10, points: int = 50_000) -> tuple:
    rng = np.random.default_rng(1)
    clouds = np.zeros((frames, vehicles, points, 4), np.float16)
    filled = int(0.9 * points)
    clouds[:, :, :filled, :2] = rng.uniform(-100, 100, (frames, vehicles, filled, 2))
    clouds[:, :, :filled, 2] = rng.uniform(-2, 1, (frames, vehicles, filled))
    clouds[:, :, :filled, 3] = rng.uniform(0, 1, (frames, vehicles, filled))
    poses = np.zeros((frames, vehicles, 6), np.float32)
    poses[..., :2] = rng.uniform(-50, 50, (frames, vehicles, 2))
    poses[..., 2], poses[..., 4] = 2.0, rng.uniform(-180, 180, (frames, vehicles))
    boxes = np.concatenate([poses[..., :3], poses[..., 4:5], np.zeros((frames, vehicles, 1)),
                            np.broadcast_to([4.2, 1.9, 1.6], (frames, vehicles, 3))], axis=-1).astype(np.float32)
    walkers = np.concatenate([rng.uniform(-50, 50, (frames, 5, 2)), np.full((frames, 5, 1), 0.9),
                              np.zeros((frames, 5, 2)), np.broadcast_to([0.6, 0.6, 1.8], (frames, 5, 3))], axis=-1)
    path = root / "snippet.hdf5"
    with h5py.File(path, "w") as handle:
        for key, value in (("point_cloud", clouds), ("lidar_pose", poses), ("vehicle_boundingbox", boxes),
                           ("pedestrian_boundingbox", walkers.astype(np.float32))):
            handle.create_dataset(key, data=value, compression="gzip", compression_opts=9)
    dataset = CODD(path)

    def ours():
        for frame in dataset:
            assert len(frame.cavs) == vehicles

    def baseline():
        with h5py.File(path, "r") as handle:
            for k in range(frames):
                for key in ("point_cloud", "lidar_pose", "vehicle_boundingbox", "pedestrian_boundingbox"):
                    handle[key][k]

    return ("CODD, gzip 9", f"{vehicles} vehicles x {points:,} points (float16)", median_rate(ours, frames, repeats),
            median_rate(baseline, frames, repeats), "-")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=20, help="frames per recording (default 20)")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes, median reported (default 3)")
    parser.add_argument("--points", type=int, default=30_000, help="points per OPV2V cloud (default 30000)")
    parser.add_argument("--codd-points", type=int, default=50_000, help="points per CODD cloud (default 50000)")
    parser.add_argument("--ascii", action="store_true", help="also time ascii PCD (how OPV2V ships; slow)")
    args = parser.parse_args(argv)
    encodings = ["binary", "binary_compressed"] + (["ascii"] if args.ascii else [])
    with tempfile.TemporaryDirectory() as folder:
        rows = bench_opv2v(Path(folder), args.frames, args.repeats, args.points, encodings)
        rows.append(bench_codd(Path(folder), args.frames, args.repeats, points=args.codd_points))
    print(f"Reading frames, median of {args.repeats} passes over {args.frames} frames (frames/s, higher is better):")
    print()
    print("| recording | frame | ours: Frame objects | baseline: bare library read | ours / baseline "
          "| bare read, C yaml loader |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, size, ours, baseline, baseline_c in rows:
        print(f"| {name} | {size} | {ours:.1f} | {baseline:.1f} | {ours / baseline:.2f} | {baseline_c} |")


if __name__ == "__main__":
    main()
