"""Evaluate detectors on recorded frames: AP@0.3 / 0.5 / 0.7 for vehicles and AP@0.1 for pedestrians, overall
and by the number of cooperating CAVs, as a Markdown table and as JSON.

    python -m perception.evaluation.evaluate --checkpoint lite-sada --data runs/coop-synth/test --json test.json
    python -m perception.evaluation.evaluate --all-pretrained --data runs/coop-synth/test runs/coop-synth/heldout

Every frame is scored for one receiver, the frame's first CAV (the ego), with the fixed group of
:func:`perception.datasets.samples.fixed_group`: the ego and its nearest CAVs within communication range, at most
``max_cav``. Ground truth is every object inside the ego's range with a LiDAR point from some member of the
group (the OPV2V convention), the same for every model and every number of CAVs. With ``k`` CAVs the ego
fuses its ``k - 1`` nearest partners (all of them in a frame whose group is smaller); ``k = 1`` is the ego
alone. Detections are cropped to the ego's range (the shipped detectors report only those already). AP ranks
detections globally by score (VOC; ``perception.evaluation.metrics``'s ``sort="global"``). That is
``conventions="coopenv"``; ``conventions="opencood"`` (``--conventions opencood``) scores as OpenCOOD's evaluation
does instead: its ego and group, its ground truth (the ego's own box kept when a partner sees it, all corners
inside its fixed 280 x 80 m range), its crop of the detections and frame-order AP
(:mod:`perception.evaluation.conventions` lists the differences).

Besides AP, the recall of the whole group's detections on two subsets of the ground truth: the
objects the ego has no LiDAR point on but some other member of the group has (``partner_only``: what only
cooperation can find) and the objects the ego sees itself (``ego_seen``), per class, counting detections
scored at least :data:`RECALL_MIN_SCORE` that match at BEV IoU 0.5 for vehicles and 0.1 for pedestrians
(:data:`RECALL_IOU`; 0.5 is out of reach of a 0.6 m box on 0.8 m anchors, so pedestrians keep their AP
threshold). The Markdown table shows the vehicles' partner-only recall.

``pose_noise = (metres, degrees)`` scores the frames again with every partner's pose off by Gaussian errors of
those standard deviations in x, y and yaw (V2X-ViT's robustness setting is 0.2 m and 0.2 degrees), drawn per
frame from ``(seed, frame index)``, so every model sees the same errors. The ground truth stays exact; what the
receiver moves with the pose (partners' boxes, clouds or maps) moves wrongly, and a partner encodes its map
in the orientation it believes it has. ``delay_ms = (low, high)`` adds the environment's latency: each partner's
cloud and pose are those of the earlier frame of its episode that a message of a latency uniform in that range
carries (``--delay-ms 10 130`` on frames recorded at 10 Hz: one frame stale, sometimes two, as the default
``v2x-vit`` channel delivers them), against the ego's current ground truth.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from perception.datasets.common import EpisodeSequence
from perception.datasets.latency import delay_pair, delayed_frame
from perception.datasets.samples import (
    SceneLayout,
    group_ground_truth,
    open_frames,
    perturb_poses,
)
from perception.datasets.scene import Frame
from perception.evaluation.conventions import (
    CONVENTIONS,
    ap_sort,
    cav_names,
    check_conventions,
    evaluation_ground_truth,
    evaluation_group,
    kept_detections,
)
from perception.evaluation.metrics import APEvaluator, matched_ground_truth
from perception.models.detector import CooperativeDetector
from perception.models.pretrained import pretrained_names
from perception.models.resolve import resolve_detector
from perception.models.structures import Request

__all__ = ["IOU_THRESHOLDS", "RECALL_IOU", "RECALL_MIN_SCORE", "evaluate", "partner_only_mask", "load_detector",
           "format_table", "main"]

IOU_THRESHOLDS = {0: (0.3, 0.5, 0.7), 1: (0.1,)}
CLASS_NAMES = {0: "vehicle", 1: "pedestrian"}
RECALL_IOU = {0: 0.5, 1: 0.1}
RECALL_MIN_SCORE = 0.3


def _ap_dict(result: dict[int, dict[float, float]]) -> dict[str, dict[str, float | None]]:
    """``APEvaluator.result()`` with class names and string thresholds; NaN (no ground truth) as None."""
    return {CLASS_NAMES[label]: {f"{t:g}": (None if math.isnan(ap) else ap) for t, ap in per.items()}
            for label, per in result.items()}


def partner_only_mask(layout: SceneLayout, group: Sequence[int], config) -> np.ndarray:
    """(K,) bool over ``crop_to_range(*group_ground_truth(layout, group, "group"), config)``, in its order: the
    objects the ego (``group[0]``) has no LiDAR point on, so that only another member sees them."""
    boxes, _ = group_ground_truth(layout, group, "group")
    if not len(layout.ids):
        return np.zeros(0, bool)
    ego = group[0]
    keep = (layout.num_points[:, list(group)].sum(axis=1) > 0) & (layout.ids != layout.cav_object_ids[ego])
    return (layout.num_points[keep, ego] == 0)[config.in_range(boxes)]


class _SubsetRecall:
    """Objects and detected objects per class on one subset of the ground truth, over frames."""

    def __init__(self):
        self.objects = {name: 0 for name in CLASS_NAMES.values()}
        self.found = {name: 0 for name in CLASS_NAMES.values()}

    def add(self, subset: np.ndarray, matched: np.ndarray, labels: np.ndarray) -> None:
        for label, name in CLASS_NAMES.items():
            mine = subset & (labels == label)
            self.objects[name] += int(mine.sum())
            self.found[name] += int((mine & matched).sum())

    def result(self) -> dict:
        return {name: {"objects": self.objects[name], "found": self.found[name],
                       "recall": self.found[name] / self.objects[name] if self.objects[name] else None}
                for name in CLASS_NAMES.values()}


def _extent(config) -> tuple[float, float, float, float]:
    """The preset's x, y range as (x_min, y_min, x_max, y_max)."""
    x0, y0, _, x1, y1, _ = config.point_range
    return x0, y0, x1, y1


def _cropped(detections, config, conventions: str = "coopenv") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes, scores and labels of the detections the conventions score (coopenv: centre inside the preset's x, y
    range; :func:`perception.evaluation.conventions.kept_detections`)."""
    inside = kept_detections(detections.boxes, _extent(config), conventions)
    return detections.boxes[inside], detections.scores[inside], detections.labels[inside]


def evaluate(detector: CooperativeDetector, frames: EpisodeSequence, max_cav: int | None = None,
             by_cavs: bool = True, max_frames: int | None = None, stride: int = 1, progress: bool = True,
             pose_noise: Sequence[float] = (0.0, 0.0), seed: int = 0,
             delay_ms: Sequence[float] = (0.0, 0.0), conventions: str = "coopenv") -> dict:
    """AP of ``detector`` over ``frames`` (every ``stride``-th of the first ``max_frames``), overall (the whole
    fixed group) and, with ``by_cavs``, for 1 to ``max_cav`` cooperating CAVs; the median time of one frame
    (every member encoded with its own detections, then the ego's fused detection) in ms; with the partners'
    poses off by ``pose_noise`` (metres, degrees) drawn from ``(seed, frame index)``; with ``delay_ms = (low,
    high)``, each partner's cloud and pose those of the earlier frame a message of a latency uniform in that
    range carries (:func:`perception.datasets.latency.delayed_frame`; drawn from ``(seed, frame index, 2)``; the
    ground truth stays the ego's current one). ``conventions`` (:data:`perception.evaluation.conventions.CONVENTIONS`)
    picks the ego, its group, the ground truth, the detections scored and the AP order: ``"coopenv"`` (this
    module's description) or ``"opencood"`` (OpenCOOD's evaluation). Returns a JSON-able dict."""
    from tqdm import tqdm

    check_conventions(conventions)
    config = detector.config
    max_cav = config.max_cav if max_cav is None else int(max_cav)
    if not 1 <= max_cav <= config.max_cav:
        raise ValueError(f"max_cav must be in [1, {config.max_cav}], got {max_cav}")
    if stride < 1:
        raise ValueError(f"stride must be at least 1, got {stride}")
    pose_noise = tuple(float(v) for v in pose_noise)
    if len(pose_noise) != 2 or not all(math.isfinite(v) and v >= 0 for v in pose_noise):
        raise ValueError(f"pose_noise must be two non-negative numbers (metres, degrees), got {pose_noise}")
    delay_ms = delay_pair(delay_ms)
    indices = range(0, len(frames) if max_frames is None else min(len(frames), int(max_frames)), stride)
    kind = detector.default_request
    sort = ap_sort(conventions)
    overall = APEvaluator(IOU_THRESHOLDS, sort=sort)
    per_k = {k: APEvaluator(IOU_THRESHOLDS, sort=sort) for k in range(1, max_cav + 1)} if by_cavs else {}
    group_sizes, times = [], []
    ground_truth = {name: 0 for name in CLASS_NAMES.values()}
    partner_only, ego_seen = _SubsetRecall(), _SubsetRecall()
    detector.eval()
    for index in tqdm(indices, desc=f"evaluate {detector.fusion_name}", disable=not progress):
        frame = frames[index]
        layout = SceneLayout.from_frame(frame)
        group = evaluation_group(layout, cav_names(frame), max_cav, config.communication_range, conventions)
        gt_boxes, gt_labels, only_partners = evaluation_ground_truth(layout, group, _extent(config), conventions)
        for label, name in CLASS_NAMES.items():
            ground_truth[name] += int(np.sum(gt_labels == label))
        members = group[:1] if kind is None else group
        cavs = list(frame.cavs.values())
        clouds = [cavs[k].points for k in members]
        poses = layout.poses[members]
        if any(delay_ms) and len(members) > 1:
            clouds, poses = _delayed_members(frames, index, frame, members, delay_ms, seed)
        if any(pose_noise):
            poses = perturb_poses(poses, *pose_noise, np.random.default_rng((seed, index)))
        with torch.no_grad():
            start = time.perf_counter()
            encoding = detector.encode(clouds, poses)
            partners = {} if kind is None else {j: kind for j in range(1, len(members))}
            full = detector.detect_batch(encoding, [Request(0, partners)])[0]
            times.append(time.perf_counter() - start)
            fewer = [Request(0, {j: kind for j in range(1, k)}) for k in range(1, len(members))] if per_k else []
            detections = detector.detect_batch(encoding, fewer) + [full]
        group_sizes.append(len(group))
        boxes, scores, labels = _cropped(full, config, conventions)
        overall.add(boxes, scores, gt_boxes, labels, gt_labels)
        matched = matched_ground_truth(boxes, scores, gt_boxes, labels, gt_labels, RECALL_IOU, RECALL_MIN_SCORE)
        partner_only.add(only_partners, matched, gt_labels)
        ego_seen.add(~only_partners, matched, gt_labels)
        for k, evaluator in per_k.items():
            boxes, scores, labels = _cropped(detections[min(k, len(detections)) - 1], config, conventions)
            evaluator.add(boxes, scores, gt_boxes, labels, gt_labels)
    sizes = np.array(group_sizes)
    return {
        "fusion": detector.fusion_name,
        "fusion_options": dict(detector.fusion_options),
        "preset": config.name,
        "parameters": detector.num_parameters(),
        "frames": len(indices),
        "pose_noise": list(pose_noise),
        "delay_ms": list(delay_ms),
        "ground_truth": ground_truth,
        "mean_group_size": float(sizes.mean()) if len(sizes) else None,
        "ap": _ap_dict(overall.result()),
        "by_cavs": {str(k): _ap_dict(e.result()) for k, e in per_k.items()},
        "frames_with_at_least": {str(k): int(np.sum(sizes >= k)) for k in per_k},
        "inference_ms": 1000 * statistics.median(times) if times else None,
        "threads": torch.get_num_threads(),
        "conventions": conventions,
        "sort": sort,
        "partner_only": partner_only.result(),
        "ego_seen": ego_seen.result(),
        "recall_iou": {CLASS_NAMES[k]: v for k, v in RECALL_IOU.items()},
        "recall_min_score": RECALL_MIN_SCORE,
    }


def _delayed_members(frames: EpisodeSequence, index: int, current: Frame, members: Sequence[int],
                     delay_ms: tuple[float, float], seed: int) -> tuple[list[np.ndarray], np.ndarray]:
    """The clouds and world poses of frame ``index``'s (``current``, already read) ``members`` (ego first), each
    partner's from the frame its message carries after a latency drawn uniform in ``delay_ms``."""
    loaded = {index: current}

    def frame(j: int):
        if j not in loaded:
            loaded[j] = frames[j]
        return loaded[j]

    ids = list(loaded[index].cavs)
    first = frames.episode_start(index)
    delays = np.random.default_rng((seed, index, 2)).uniform(*delay_ms, len(members) - 1) / 1000.0
    chosen = [loaded[index].cavs[ids[members[0]]]]
    for k, delay in zip(members[1:], delays, strict=True):
        j = delayed_frame(lambda f: frame(f).timestamp, first, index, float(delay),
                          lambda f, cav=ids[k]: cav in frame(f).cavs)
        chosen.append(frame(j).cavs[ids[k]])
    return [c.points for c in chosen], np.stack([c.pose for c in chosen])


# A checkpoint file, or a shipped detector by name: the one resolution the package has.
load_detector = resolve_detector


def _percent(value) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}"


def format_table(runs: Sequence[dict]) -> str:
    """Markdown: one row per checkpoint, per data split AP@0.5 / 0.7 (vehicles) and AP@0.1 (pedestrians),
    then parameters and the median inference time of the first split, then per split the recall on the
    vehicles only partners see (``n/a`` for runs without them, or from before the column existed)."""
    splits = list(dict.fromkeys(_split(run) for run in runs))
    models = list(dict.fromkeys(run["checkpoint"] for run in runs))
    found = {(run["checkpoint"], _split(run)): run for run in runs}
    header = "| model | " + " | ".join(f"{s} veh AP@0.5 | veh AP@0.7 | ped AP@0.1" for s in splits)
    recall_header = " | ".join(f"{s} partner-only veh recall" for s in splits)
    lines = [header + " | parameters | ms / frame | " + recall_header + " |",
             "|" + " --- |" * (2 + 3 * len(splits) + 1 + len(splits))]
    for model in models:
        cells = []
        for split in splits:
            run = found.get((model, split))
            ap = run["ap"] if run else {}
            cells += [_percent(ap.get("vehicle", {}).get("0.5")), _percent(ap.get("vehicle", {}).get("0.7")),
                      _percent(ap.get("pedestrian", {}).get("0.1"))]
        first = found.get((model, splits[0])) or next(r for r in runs if r["checkpoint"] == model)
        ms = "n/a" if first["inference_ms"] is None else f"{first['inference_ms']:.0f}"
        recalls = []
        for split in splits:
            run = found.get((model, split)) or {}
            vehicles = run.get("partner_only", {}).get("vehicle", {})
            shown = _percent(vehicles.get("recall"))
            recalls.append(shown if shown == "n/a" else f"{shown} ({vehicles['found']}/{vehicles['objects']})")
        lines.append(f"| {model} | " + " | ".join(cells) + f" | {first['parameters']:,} | {ms} | "
                     + " | ".join(recalls) + " |")
    return "\n".join(lines)


def _split(run: dict) -> str:
    """A table column group: the recording's folder name, and the pose noise and latency when there were."""
    metres, degrees = run.get("pose_noise", (0.0, 0.0))
    low, high = run.get("delay_ms", (0.0, 0.0))
    conditions = ([f"{metres:g} m / {degrees:g} deg noise"] if metres or degrees else []) \
        + ([f"{low:g}-{high:g} ms latency"] if low or high else [])
    return Path(run["data"]).name + (f" ({', '.join(conditions)})" if conditions else "")


def format_by_cavs(run: dict) -> str:
    """Markdown: AP by the number of cooperating CAVs of one run."""
    lines = ["| CAVs | frames with at least | veh AP@0.3 | veh AP@0.5 | veh AP@0.7 | ped AP@0.1 |",
             "| --- | --- | --- | --- | --- | --- |"]
    for k, ap in run["by_cavs"].items():
        vehicle, pedestrian = ap.get("vehicle", {}), ap.get("pedestrian", {})
        lines.append(f"| {k} | {run['frames_with_at_least'][k]} | {_percent(vehicle.get('0.3'))} | "
                     f"{_percent(vehicle.get('0.5'))} | {_percent(vehicle.get('0.7'))} | "
                     f"{_percent(pedestrian.get('0.1'))} |")
    return "\n".join(lines)


def _window(text: str | None) -> tuple[int | None, int | None] | None:
    if text is None:
        return None
    start, _, stop = text.partition(":")
    return (int(start) if start else None, int(stop) if stop else None)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception.evaluation.evaluate",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", nargs="+", default=[], help="checkpoint files or shipped detector names")
    parser.add_argument("--all-pretrained", action="store_true", help="every shipped detector")
    parser.add_argument("--data", nargs="+", required=True, help="recordings (OPV2V, export, coop-synth split, CODD)")
    parser.add_argument("--frames", help="window START:STOP of every episode (e.g. 100: for CODD's test frames)")
    parser.add_argument("--max-frames", type=int, help="evaluate only the first N frames of each recording")
    parser.add_argument("--stride", type=int, default=1, help="evaluate every k-th frame (default 1: all)")
    parser.add_argument("--max-cav", type=int, help="largest group (default: the preset's max_cav)")
    parser.add_argument("--no-by-cavs", action="store_true", help="skip the sweep over the number of CAVs")
    parser.add_argument("--pose-noise", nargs=2, type=float, metavar=("METRES", "DEGREES"),
                        help="also score every recording with the partners' poses off by Gaussian errors of these "
                             "stds in x, y and yaw (V2X-ViT's: 0.2 0.2), drawn per frame from --seed")
    parser.add_argument("--delay-ms", nargs=2, type=float, metavar=("LOW", "HIGH"),
                        help="also score every recording with each partner's data as late as a message of a latency "
                             "uniform in LOW..HIGH ms delivers them (with --pose-noise's errors too, if given); "
                             "frames recorded at the environment's 10 Hz give its staleness")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pose errors and latencies (default 0)")
    parser.add_argument("--conventions", default="coopenv", choices=CONVENTIONS,
                        help="coopenv (default: this project's) or opencood (OpenCOOD's evaluation, as the OPV2V, "
                             "V2X-ViT and AdaFusion papers report: its ego, group, ground truth, range and "
                             "frame-order AP; docs/conventions.md)")
    parser.add_argument("--json", help="write every result to this JSON file")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = list(args.checkpoint)
    if args.all_pretrained:
        names += [n for n in pretrained_names() if n not in names]
    if not names:
        parser.error("give --checkpoint or --all-pretrained")
    runs = []
    recordings = {path: open_frames(path, _window(args.frames)) for path in args.data}
    for name in names:
        detector = load_detector(name, device=args.device)
        for path, frames in recordings.items():
            noise = tuple(args.pose_noise) if args.pose_noise else (0.0, 0.0)
            conditions = [((0.0, 0.0), (0.0, 0.0))] + ([(noise, (0.0, 0.0))] if args.pose_noise else []) \
                + ([(noise, tuple(args.delay_ms))] if args.delay_ms else [])
            for pose_noise, delay_ms in conditions:
                result = evaluate(detector, frames, max_cav=args.max_cav, by_cavs=not args.no_by_cavs,
                                  max_frames=args.max_frames, stride=args.stride, progress=not args.quiet,
                                  pose_noise=pose_noise, seed=args.seed, delay_ms=delay_ms,
                                  conventions=args.conventions)
                runs.append({"checkpoint": name, "data": path, **result})
                if not args.no_by_cavs:
                    print(f"\n{name} on {_split(runs[-1])}: AP (%) by number of CAVs\n\n"
                          f"{format_by_cavs(runs[-1])}")
    scored = ("frames scored for their first CAV, global sort" if args.conventions == "coopenv" else
              "OpenCOOD's conventions (its ego, group and ground truth; frame-order AP)")
    print(f"\nAP (%), {scored}, {args.threads} thread(s):\n")
    print(format_table(runs))
    if args.json:
        from perception.utils.io import atomic_write

        text = (json.dumps({"command": " ".join(["python -m perception.evaluation.evaluate", *(argv or sys.argv[1:])]),
                            "runs": runs}, indent=2) + "\n").encode()
        atomic_write(args.json, lambda handle: handle.write(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
