"""Detector cost per frame against the number of vehicles, split by stage, and pillarisation throughput.

    python benchmarks/perception.py                    # lite and paper-opv2v, 1 to 7 vehicles
    python benchmarks/perception.py --presets lite --vehicles 4 --device cuda

Each frame: every vehicle's cloud is encoded once (pillars, PFN, backbone, shrink header), its own
detections decoded (what each needs alone), the partners' maps warped into one receiver's grid, fused,
and the receiver's head run and decoded. Clouds are synthetic LiDAR-like scenes (box surfaces and ground
around each vehicle). The untrained head is given planted scores near the objects so that NMS works on
as many candidates as a trained one would. Times are medians; the baseline of the pillarisation row is
spconv's CPU ``PointToVoxel`` (OpenCOOD's voxeliser) on the same cloud less the own vehicle's points, when spconv
is installed (``pip install -e '.[bench]'``, as ``make bench`` does); the two must find as many pillars, or the
script fails.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and its name would hide the perception package.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
import torch  # noqa: E402

from perception.datasets.synthetic import synthetic_cloud, synthetic_scene  # noqa: E402
from perception.models.config import load_preset  # noqa: E402
from perception.models.detector import CooperativeDetector  # noqa: E402
from perception.models.head import assign_targets, decode_detections  # noqa: E402
from perception.models.pillars import PillarGrid, pillarize  # noqa: E402
from perception.models.warp import bev_affine, warp  # noqa: E402
from perception.utils.geometry import invert_pose, pose_matrix, relative  # noqa: E402


def timed(function: Callable, repeats: int, device: torch.device) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        result = function()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def make_frame(rng: np.random.Generator, n: int, points: int, extent: float):
    """World boxes, n poses spread over the scene, and each vehicle's cloud of about ``points`` points."""
    boxes, _ = synthetic_scene(rng, n_vehicles=40, n_pedestrians=10, extent=extent)
    poses = np.stack([pose_matrix(*boxes[k, :2], 1.8, yaw=boxes[k, 6]) for k in range(n)])
    ground = points // 2
    per_box = max((points - ground) // len(boxes), 1)
    clouds = [synthetic_cloud(rng, boxes, invert_pose(p), per_box=per_box, ground=ground, radius=extent)
              for p in poses]
    return boxes, poses, clouds


def planted_logits(detector: CooperativeDetector, logits: torch.Tensor, boxes_in_frame: np.ndarray) -> torch.Tensor:
    """Scores of 0.5-0.9 on the anchors a trained head fires on (those that would be positive in training,
    IoU above the class's threshold with an object), -5 elsewhere: a trained head's candidate count."""
    objects = torch.as_tensor(boxes_in_frame, dtype=torch.float32, device=logits.device)
    labels, _ = assign_targets(detector.anchors, objects, torch.zeros(len(objects), dtype=torch.long,
                                                                      device=logits.device))
    positive = torch.nonzero(labels == 1).flatten()
    planted = torch.full_like(logits, -5.0)
    planted[positive] = torch.linspace(0.0, 2.0, len(positive), device=logits.device)
    return planted


def frame_rows(preset: str, fusion: str, vehicles: list[int], points: int, repeats: int, device: torch.device):
    torch.manual_seed(0)
    detector = CooperativeDetector(preset, fusion, device=str(device)).eval()
    rng = np.random.default_rng(0)
    return [frame_row(detector, rng, n, points, repeats, device) for n in vehicles]


@torch.no_grad()
def frame_row(detector: CooperativeDetector, rng: np.random.Generator, n: int, points: int, repeats: int,
              device: torch.device) -> tuple:
    config = detector.config
    extent = max(abs(v) for v in config.point_range[:2] + config.point_range[3:5]) * 0.6
    boxes, poses, clouds = make_frame(rng, n, points, extent)
    tensors = detector._clouds(clouds)
    detector.encode(tensors, poses)  # warm-up
    t_encode, (maps, _) = timed(lambda: detector._local_maps(tensors), repeats, device)
    encoding = detector.encode(tensors, poses, with_ego=False)
    t_solo_head, _ = timed(lambda: detector.head_outputs(detector._ego_maps(encoding)), repeats, device)
    x0, y0, _, x1, y1, _ = config.point_range
    mask = torch.ones(1, 1, *maps.shape[2:], dtype=torch.bool, device=device)
    stack, t_warp = maps[:1][None], 0.0
    if n > 1:
        theta = bev_affine(np.stack([relative(poses[0], poses[k]) for k in range(1, n)]), (x0, y0, x1, y1))
        t_warp, (warped, valid) = timed(lambda: warp(maps[1:], theta), repeats, device)
        stack = torch.cat([maps[:1], warped])[None]
        mask = torch.cat([torch.ones_like(valid[:1]), valid])[None]
    fused, t_fuse = maps[:1], 0.0
    if detector.fusion is not None:
        t_fuse, fused = timed(lambda: detector.fusion(stack, mask), repeats, device)
    t_head, (logits, residuals) = timed(lambda: detector.head_outputs(fused), repeats, device)
    in_frame = (boxes[:, :2] - poses[0][:2, 3]) @ poses[0][:2, :2]
    planted = planted_logits(detector, logits[0], np.column_stack([in_frame, boxes[:, 2:]]))
    t_nms, detections = timed(lambda: decode_detections(planted, residuals[0], detector.anchors, config),
                              repeats, device)
    # Every vehicle also decodes its own detections once (its own head, then one NMS each).
    t_own = t_solo_head + n * t_nms
    receiver = t_encode + t_warp + t_fuse + t_head + t_nms
    return (config.name, detector.fusion_name, n, len(clouds[0]), t_encode, t_warp, t_fuse, t_head, t_nms, receiver,
            t_own, receiver + t_own, len(detections))


def pillar_rows(preset: str, points: int, repeats: int, device: torch.device):
    config = load_preset(preset)
    grid = PillarGrid.from_config(config)
    rng = np.random.default_rng(1)
    extent = max(abs(v) for v in config.point_range[:2] + config.point_range[3:5]) * 0.6
    _, _, clouds = make_frame(rng, 1, points, extent)
    cloud = torch.from_numpy(clouds[0]).to(device)
    ours, result = timed(lambda: pillarize([cloud], grid, config.max_points_per_pillar, config.max_pillars_test,
                                           config.own_vehicle), repeats, device)
    row = [preset, len(cloud), result.num_pillars, ours, None]
    try:
        from spconv.pytorch.utils import PointToVoxel
    except ImportError:
        return row
    if device.type == "cpu":
        x0, y0, z0, x1, y1, z1 = config.point_range
        voxeliser = PointToVoxel(vsize_xyz=[*config.pillar_size, z1 - z0], coors_range_xyz=list(config.point_range),
                                 num_point_features=4, max_num_voxels=config.max_pillars_test,
                                 max_num_points_per_voxel=config.max_points_per_pillar, device=device)
        # spconv has no own-vehicle box: it gets the cloud without those points (ours drops them as it goes).
        ox0, oy0, ox1, oy1 = config.own_vehicle
        own = (cloud[:, 0] >= ox0) & (cloud[:, 0] <= ox1) & (cloud[:, 1] >= oy0) & (cloud[:, 1] <= oy1)
        outside = cloud[~own].contiguous()
        theirs, (_, coordinates, _) = timed(lambda: voxeliser(outside), repeats, device)
        row[4] = theirs
        if len(coordinates) != result.num_pillars:
            raise SystemExit(f"disagreement with spconv ({preset}, {len(cloud)} points): {result.num_pillars} "
                             f"pillars, spconv {len(coordinates)}")
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["lite", "paper-opv2v"])
    parser.add_argument("--fusion", default="sada")
    parser.add_argument("--vehicles", nargs="+", type=int, default=[1, 2, 3, 4, 5, 6, 7])
    parser.add_argument("--points", type=int, default=30000, help="points per cloud (default 30000)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, device {device}"
          f"{' (' + torch.cuda.get_device_name() + ')' if device.type == 'cuda' else ''}, "
          f"{torch.get_num_threads()} threads, median of {args.repeats}\n")
    print(f"Milliseconds per frame, fusion {args.fusion!r}. 'one receiver' = encode every vehicle + warp + fuse"
          " + head + NMS for one receiver; 'own detections' = every vehicle's own head and NMS, which the"
          " environment also needs (its ego-only baseline).\n")
    print("| preset | vehicles | points each | encode all | warp | fuse | head | NMS | one receiver "
          "| own detections | both | boxes |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for preset in args.presets:
        vehicles = [n for n in args.vehicles if n <= load_preset(preset).max_cav]
        for row in frame_rows(preset, args.fusion, vehicles, args.points, args.repeats, device):
            p, _, n, pts, *times, boxes = row
            cells = " | ".join(f"{1e3 * t:.1f}" for t in times)
            print(f"| {p} | {n} | {pts} | {cells} | {boxes} |")
    print("\nPillarisation (range crop, own-vehicle removal, pillar assignment and limits) of one cloud:\n")
    print("| preset | points | pillars | ours (ms) | ours (M points/s) | spconv PointToVoxel (ms) | ratio |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for preset in args.presets:
        for points in sorted({args.points, 120000}):
            p, pts, pillars, ours, theirs = pillar_rows(preset, points, args.repeats, device)
            spconv = "not installed" if theirs is None else f"{1e3 * theirs:.1f}"
            ratio = "" if theirs is None else f"{theirs / ours:.1f}x"
            print(f"| {p} | {pts} | {pillars} | {1e3 * ours:.1f} | {pts / ours / 1e6:.1f} | {spconv} | {ratio} |")


if __name__ == "__main__":
    main()
