"""Speed of rotated BEV IoU, NMS and AP evaluation beside shapely, measured in the same run.

    python benchmarks/boxes.py            # the full sizes of the Foundation issue
    python benchmarks/boxes.py --scale 0.1

Baselines: shapely 2's vectorised polygon intersection for IoU (polygons built beforehand, not timed),
greedy NMS whose IoU row per kept box comes from that vectorised path, and OpenCOOD's evaluation: one
detection at a time against a list of shapely polygons, once per IoU threshold. Each row gives the median
of several runs and the ratio baseline / ours; results are checked to agree.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import shapely
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.evaluation.metrics import APEvaluator  # noqa: E402
from perception.utils.boxes import bev_iou, nms  # noqa: E402
from tests.perception import shapely_reference as ref  # noqa: E402


def median_time(function, repeats: int, warm_up: bool = True) -> tuple[float, object]:
    """Median wall time of ``repeats`` calls, after one untimed call (compiled kernels load on first use)."""
    times, result = [], function() if warm_up else None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


AGREEMENT = 1e-6  # largest |ours - reference| accepted for IoU and AP; the script fails beyond it


def random_boxes(rng: np.random.Generator, n: int, spread: float) -> np.ndarray:
    boxes = np.zeros((n, 7))
    boxes[:, :2] = rng.uniform(-spread, spread, (n, 2))
    boxes[:, 3:6] = rng.uniform(0.5, 5.0, (n, 3))
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n)
    return boxes


def shapely_iou(pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    union = shapely.area(pa)[:, None] + shapely.area(pb)[None, :] - inter
    return inter / union


def shapely_nms(polygons: np.ndarray, scores: np.ndarray, threshold: float) -> list[int]:
    order = list(np.argsort(-scores, kind="stable"))
    areas = shapely.area(polygons)
    keep = []
    while order:
        best, rest = order[0], np.array(order[1:], dtype=np.int64)
        keep.append(int(best))
        if not len(rest):
            break
        inter = shapely.area(shapely.intersection(polygons[best], polygons[rest]))
        iou = inter / (areas[best] + areas[rest] - inter)
        order = list(rest[iou <= threshold])
    return keep


def detection_frames(rng: np.random.Generator, n_frames: int, n_gt: int, n_det: int) -> list[tuple]:
    frames = []
    for _ in range(n_frames):
        gt = random_boxes(rng, n_gt, 50.0)
        gt[:, 3:6] = [3.9, 1.6, 1.56]
        hits = gt[rng.uniform(size=n_gt) < 0.8]
        hits = hits + rng.normal(0, 1, hits.shape) * [0.3, 0.3, 0, 0, 0, 0, 0.05]
        false = random_boxes(rng, max(n_det - len(hits), 0), 50.0)
        pred = np.concatenate([hits, false])[:n_det]
        frames.append((pred, rng.uniform(0, 1, len(pred)), gt))
    return frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", type=float, default=1.0, help="shrink every size by this factor")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows, failures = [], []

    n = max(int(1000 * args.scale), 10)
    for name, spread in (("scene, 100 m square", 50.0), ("dense, 6 m square", 3.0)):
        a, b = random_boxes(rng, n, spread), random_boxes(rng, n, spread)
        pa, pb = ref.polygons(a), ref.polygons(b)
        ours, got = median_time(lambda a=a, b=b: bev_iou(a, b), args.repeats)
        theirs, expected = median_time(lambda pa=pa, pb=pb: shapely_iou(pa, pb), max(args.repeats // 2, 1))
        error = np.abs(got - expected).max()
        if not error <= AGREEMENT:
            failures.append(f"bev_iou ({name}) differs from shapely by {error:.1e}")
        name += f": {(expected > 0).mean():.1%} of pairs overlap"
        rows.append((f"bev_iou {n} x {n}, {name}", ours, theirs, f"max |diff| {error:.1e}"))

    n_nms = max(int(5000 * args.scale), 10)
    centres = random_boxes(rng, n_nms // 10, 60.0)
    boxes = np.repeat(centres, 10, axis=0)
    boxes[:, :2] += rng.normal(0, 0.5, (len(boxes), 2))
    scores = rng.uniform(0, 1, len(boxes))
    polygons = ref.polygons(boxes)
    ours, kept = median_time(lambda: nms(boxes, scores, 0.15), args.repeats)
    theirs, kept_ref = median_time(lambda: shapely_nms(polygons, scores, 0.15), max(args.repeats // 2, 1))
    same = "same boxes kept" if list(kept) == kept_ref else "DIFFERENT boxes kept"
    if list(kept) != kept_ref:
        failures.append("nms keeps other boxes than the shapely reference")
    rows.append((f"nms {len(boxes)} boxes ({len(kept)} kept), IoU 0.15", ours, theirs, same))

    n_frames = max(int(2000 * args.scale), 5)
    frames = detection_frames(rng, n_frames, 20, 30)
    thresholds = (0.3, 0.5, 0.7)

    def evaluate():
        evaluator = APEvaluator(iou_thresholds=thresholds, sort="frame")
        for f in frames:
            evaluator.add(*f)
        return evaluator.result()[0]

    ours, ap = median_time(evaluate, args.repeats)
    theirs, ap_ref = median_time(
        lambda: {t: ref.average_precision(frames, t, sort="frame") for t in thresholds}, 1, warm_up=False)
    error = max(abs(ap[t] - ap_ref[t]) for t in thresholds)
    if not error <= AGREEMENT:
        failures.append(f"APEvaluator differs from the reference AP by {error:.1e}")
    rows.append((f"APEvaluator {n_frames} frames x (30 det, 20 gt), 3 IoU thresholds", ours, theirs,
                 f"AP@0.5 {100 * ap[0.5]:.2f}, max |diff| {error:.1e}"))

    print(f"torch {torch.__version__}, shapely {shapely.__version__}, {torch.get_num_threads()} threads; "
          f"median of {args.repeats} runs (baselines fewer)\n")
    print("| case | ours (ms) | shapely (ms) | speed-up | check |")
    print("| --- | ---: | ---: | ---: | --- |")
    for name, ours, theirs, check in rows:
        print(f"| {name} | {1e3 * ours:.1f} | {1e3 * theirs:.1f} | {theirs / ours:.1f}x | {check} |")
    if failures:
        raise SystemExit("disagreement with the reference: " + "; ".join(failures))


if __name__ == "__main__":
    main()
