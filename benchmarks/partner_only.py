"""Why a partner's feature map is worth less than its boxes. Recall of the shipped detectors on the
objects only a partner sees, and the measurements that locate the loss (see docs/training.md, "Diagnosis").

    python benchmarks/partner_only.py                       # 2 episodes x 30 frames, coop-synth validate seeds
    python benchmarks/partner_only.py --episodes 1 --frames 10 --models max sada
    python benchmarks/partner_only.py --data runs/coop-synth/validate --max-frames 60

Frames: live highway-env intersection traffic with coop-synth's settings (5 CAVs, 2 Hz, 5 substeps, its
validation seeds 10000 on), or a recording. Each frame is scored for its first CAV with the fixed group of
``perception.evaluation.evaluate`` (recall at BEV IoU 0.5, detections scored >= 0.3, vehicles). Rows per model:

- ``as shipped``: partners' decoded maps (``compressor.decoder(compressor.encoder(local))``) warped and fused;
- ``local maps``: the partners' uncompressed maps fused instead (the compressor bypassed);
- ``nearest warp``: decoded maps, warped by nearest-cell sampling instead of bilinear (no blur);
- ``local + nearest``: both;
- ``ego decoded``: the ego's own map replaced by its decoded map, no partners (recall on what the ego sees);
- ``partner alone``: for each partner-only object, the head on the map of a partner that sees it, warped into the
  ego's grid and fused alone (slot 0), bilinear / nearest, local / decoded; against that partner's own
  detections moved by the pose (what late fusion gets from it).

With ``max``, a yaw study: every vehicle in the ego's range a partner sees, found by the head on that partner's
local map warped alone, by the relative yaw of the two vehicles. Then the compressor's relative reconstruction
error (and the best rank-16 linear one), C-AdaFusion's excitation weight of the ego's slot, and
F-Cooper's share of cells on partner-only objects where a partner's map wins the max.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and its name would hide the perception package.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
import torch  # noqa: E402

import perception.models.stacking as stacking  # noqa: E402
from perception.datasets.samples import SceneLayout, crop_to_range, fixed_group, group_ground_truth  # noqa: E402
from perception.evaluation.evaluate import RECALL_IOU, RECALL_MIN_SCORE, partner_only_mask  # noqa: E402
from perception.evaluation.metrics import matched_ground_truth  # noqa: E402
from perception.models.head import Detections  # noqa: E402
from perception.models.merging import in_view  # noqa: E402
from perception.models.orientation import to_map_frame  # noqa: E402
from perception.models.resolve import resolve_detector  # noqa: E402
from perception.models.stacking import fusion_stack, plan_slots  # noqa: E402
from perception.models.structures import Request  # noqa: E402
from perception.utils.geometry import relative, transform_boxes  # noqa: E402

INTERMEDIATE = ("max", "avg", "c3d", "cada", "sada", "v2vnet")


def highway_frames(episodes: int, frames: int, seed: int):
    from coopenv.sources.highway import HighwaySource

    source = HighwaySource("intersection", n_cavs=5, seed=seed, frame_rate=2, substeps=5, episode_frames=frames,
                           env_config={"initial_vehicle_count": 25, "spawn_probability": 0.9})
    for episode in range(episodes):
        yield source.reset(seed + episode)  # as `coopenv export` resets episode k (coop-synth's validate split)
        for _ in range(frames - 1):
            yield source.step()


def recorded_frames(path: str, max_frames: int | None):
    from perception.datasets.samples import open_frames

    recording = open_frames(path)
    for index in range(len(recording) if max_frames is None else min(max_frames, len(recording))):
        yield recording[index]


def warp_nearest(features: torch.Tensor, theta, mask: torch.Tensor | None = None):
    """``perception.models.warp.warp`` with nearest-cell sampling: every receiver cell copies the sender cell its centre
    falls in (a single-cell peak moves, it is never spread over four cells)."""
    b, c, h, w = features.shape
    theta64 = torch.as_tensor(theta, dtype=torch.float64)
    u = (2 * torch.arange(w, dtype=torch.float64) + 1) / w - 1
    v = (2 * torch.arange(h, dtype=torch.float64) + 1) / h - 1
    uu, vv = u[None, :].expand(h, w).reshape(-1), v[:, None].expand(h, w).reshape(-1)
    us = theta64[:, 0, 0, None] * uu + theta64[:, 0, 1, None] * vv + theta64[:, 0, 2, None]
    vs = theta64[:, 1, 0, None] * uu + theta64[:, 1, 1, None] * vv + theta64[:, 1, 2, None]
    px, py = (((us + 1) * w - 1) / 2).round().long(), (((vs + 1) * h - 1) / 2).round().long()
    inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
    index = (py.clamp(0, h - 1) * w + px.clamp(0, w - 1))[:, None, :]
    warped = features.reshape(b, c, h * w).gather(2, index.expand(b, c, -1)) * inside[:, None].to(features.dtype)
    if mask is not None:
        inside &= mask.reshape(b, h * w).gather(1, index[:, 0])
    return warped.view(b, c, h, w), inside.view(b, h, w)


@contextlib.contextmanager
def warping(nearest: bool):
    original = stacking.warp
    stacking.warp = warp_nearest if nearest else original
    try:
        yield
    finally:
        stacking.warp = original


def detect_full(detector, encoding, partners, received=None, nearest=False) -> Detections:
    """The ego's detections fusing ``partners``' full maps, the received maps optionally replaced."""
    saved = encoding.received
    if received is not None:
        encoding.received = received
    try:
        with warping(nearest):
            return detector.detect_batch(encoding, [Request(0, {j: "full" for j in partners})])[0]
    finally:
        encoding.received = saved


def detect_map(detector, encoding, maps: torch.Tensor, mask: torch.Tensor) -> Detections:
    """The head on (1, C, H, W) ``maps`` of the ego's grid fused alone in slot 0 (valid where ``mask``), in the
    ego's sensor frame (maps in world axes are turned back)."""
    fused = detector.fusion(maps[:, None], mask[:, None], None)
    detections = detector._decode(*detector.head_outputs(fused))[0]
    return in_view(detector.config, detector._in_sensor_frame(detections, encoding, 0))


def partner_alone(detector, encoding, partner: int, source: torch.Tensor, nearest: bool) -> Detections:
    plan = plan_slots(detector.config, encoding, [Request(0, {partner: "full"})])
    with warping(nearest):
        stack, mask = fusion_stack(plan, encoding.local, source)
    return detect_map(detector, encoding, stack[:, 1], mask[:, 1])


def found(detections: Detections, gt_boxes, gt_labels, config) -> np.ndarray:
    inside = config.in_range(detections.boxes)
    return matched_ground_truth(detections.boxes[inside], detections.scores[inside], gt_boxes,
                                detections.labels[inside], gt_labels, RECALL_IOU, RECALL_MIN_SCORE)


class Tally:
    def __init__(self):
        self.counts = defaultdict(lambda: [0, 0])

    def add(self, key, hits: np.ndarray):
        self.counts[key][0] += int(np.sum(hits))
        self.counts[key][1] += int(np.size(hits))

    def text(self, key) -> str:
        hit, n = self.counts[key]
        return f"{hit / n:.2f} ({hit}/{n})" if n else "n/a"


def run(frames, models, threads: int, checkpoints: dict[str, str] | None = None) -> dict:
    """The study of ``models`` (shipped ``lite-<model>``, or the file ``checkpoints[model]``) over ``frames``."""
    torch.set_num_threads(threads)
    checkpoints = checkpoints or {}
    detectors = {m: resolve_detector(checkpoints.get(m, f"lite-{m}")).eval() for m in models}
    tally = Tally()
    errors, cada_ego, cada_alone, max_wins = defaultdict(list), [], [], []
    scale, pca, yaw_errors = defaultdict(list), defaultdict(list), defaultdict(list)
    n_frames, start = 0, time.perf_counter()
    first = None
    for frame in frames:
        n_frames += 1
        first = frame if first is None else first
        layout = SceneLayout.from_frame(frame)
        cavs = list(frame.cavs.values())
        for name, detector in detectors.items():
            config = detector.config
            group = fixed_group(layout, config.max_cav, config.communication_range)
            gt_boxes, gt_labels = crop_to_range(*group_ground_truth(layout, group, "group"), config)
            only = partner_only_mask(layout, group, config) & (gt_labels == 0)
            seen = ~partner_only_mask(layout, group, config) & (gt_labels == 0)
            members = group if name not in ("none",) else group[:1]
            with torch.no_grad():
                encoding = detector.encode([cavs[k].points for k in members], layout.poses[members])
                partners = list(range(1, len(members)))
                if not detector.intermediate:
                    kind = detector.default_request
                    dets = detector.detect_batch(encoding, [Request(0, {j: kind for j in partners})])[0]
                    hits = found(dets, gt_boxes, gt_labels, config)
                    tally.add((name, "as shipped", "partner-only"), hits[only])
                    tally.add((name, "as shipped", "ego-seen"), hits[seen])
                    continue
                variants = {"as shipped": {}, "local maps": {"received": encoding.local},
                            "nearest warp": {"nearest": True},
                            "local + nearest": {"received": encoding.local, "nearest": True}}
                for variant, options in variants.items():
                    hits = found(detect_full(detector, encoding, partners, **options), gt_boxes, gt_labels, config)
                    tally.add((name, variant, "partner-only"), hits[only])
                    tally.add((name, variant, "ego-seen"), hits[seen])
                ones = torch.ones(1, *encoding.local.shape[2:], dtype=torch.bool)
                for variant, own in (("ego local, alone", encoding.local[:1]),
                                     ("ego decoded, alone", encoding.received[:1])):
                    hits = found(detect_map(detector, encoding, own, ones), gt_boxes, gt_labels, config)
                    tally.add((name, variant, "ego-seen"), hits[seen])
                # Each partner-only object, with one partner that sees it (the one with most points on it).
                world_rows = np.flatnonzero(_kept_rows(layout, group, config))
                for row, gt_index in zip(world_rows[only], np.flatnonzero(only), strict=True):
                    counts = layout.num_points[row, group]
                    partner = int(np.argmax(counts))
                    one = np.zeros(len(gt_labels), bool)
                    one[gt_index] = True
                    moved = encoding.ego_detections[partner]
                    late = Detections(transform_boxes(moved.boxes, relative(layout.poses[group[0]],
                                                                            layout.poses[group[partner]])),
                                      moved.scores, moved.labels)
                    tally.add((name, "partner alone: its boxes moved (late)", "partner-only"),
                              found(late, gt_boxes, gt_labels, config)[one])
                    for source_name, source in (("local", encoding.local), ("decoded", encoding.received)):
                        for nearest in (False, True):
                            dets = partner_alone(detector, encoding, partner, source, nearest)
                            key = f"partner alone: {source_name} map, {'nearest' if nearest else 'bilinear'} warp"
                            tally.add((name, key, "partner-only"), found(dets, gt_boxes, gt_labels, config)[one])
                    if name == "max":
                        max_wins.append(_max_share(detector, encoding, partners, gt_boxes[gt_index]))
                if name == "max":
                    _yaw_study(detector, encoding, layout, group, tally, yaw_errors)
                local, decoded = encoding.local, encoding.received
                errors[name].append(float((decoded - local).norm() / local.norm()))
                scale[name].append((float(local.mean()), float(decoded.mean())))
                cells = local.permute(0, 2, 3, 1).reshape(-1, local.shape[1]).double()
                low_rank = torch.linalg.svd(cells, full_matrices=False)
                k = detector.compressor.sent_channels
                rest = low_rank.S[k:].square().sum().sqrt() / low_rank.S.square().sum().sqrt()
                pca[name].append(float(rest))
                if name == "cada":
                    cada_ego.append(_cada_weights(detector, encoding, partners))
                    cada_alone.append(_cada_weights(detector, encoding, []))
    seconds = time.perf_counter() - start
    n_only = tally.counts.get((models[-1], "as shipped", "partner-only"), [0, 0])[1]
    n_seen = tally.counts.get((models[-1], "as shipped", "ego-seen"), [0, 0])[1]
    lines = [f"{n_frames} frames, {seconds:.0f} s, recall at BEV IoU {RECALL_IOU[0]} (vehicles), score >= "
             f"{RECALL_MIN_SCORE}; {n_only} partner-only and {n_seen} ego-seen vehicles in the ego's range", "",
             "| model | variant | partner-only recall | ego-seen recall | recall on what the partner sees |",
             "| --- | --- | --- | --- | --- |"]
    models_seen = list(dict.fromkeys(n for n, _, _ in tally.counts))
    rows = list(dict.fromkeys((n, v) for n, v, _ in tally.counts))
    rows.sort(key=lambda row: (models_seen.index(row[0]), row[1].startswith("yaw study"),
                               int(row[1].split("yaw ")[-1].split("-")[0]) if row[1].startswith("yaw") else 0))
    for name, variant in rows:
        lines.append(f"| {name} | {variant} | {tally.text((name, variant, 'partner-only'))} | "
                     f"{tally.text((name, variant, 'ego-seen'))} | {tally.text((name, variant, 'partner sees'))} |")
    lines.append("")
    for name, values in errors.items():
        means = np.array(scale[name])
        lines.append(f"{name}: relative error of decoder(encoder(local)) against local: median "
                     f"{np.median(values):.3f} (min {np.min(values):.3f}, max {np.max(values):.3f}); best rank-"
                     f"{detectors[name].compressor.sent_channels} linear reconstruction (SVD of the frame's maps): "
                     f"median {np.median(pca[name]):.3f}; mean activation local {means[:, 0].mean():.3f}, decoded "
                     f"{means[:, 1].mean():.3f}")
    if cada_ego:
        weights = np.array([w for w in cada_ego if w is not None])
        alone = np.array(cada_alone)
        lines.append(f"cada: excitation weights per slot with partners, mean {np.round(weights.mean(0), 3).tolist()}; "
                     f"ego slot zero in {int(np.sum(weights[:, 0] == 0))} of {len(weights)} frames; ego alone: "
                     f"weight {np.round(alone[:, 0].mean(), 3)}, zero in {int(np.sum(alone[:, 0] == 0))} frames")
    if first is not None and "max" in detectors:
        lines.append(phase_1b_gradients(detectors["max"], first))
        lines.append(compressor_norms(detectors))
    for source, values in yaw_errors.items():
        near = np.array([v for v in values if v is not None])
        if len(near):
            lines.append(f"max, relative yaw 75-105 deg, {source}: a detection within 1.5 m of {len(near)} of "
                         f"{len(values)} vehicles, yaw error (degrees, mod 180) 10th / 50th / 90th percentile "
                         f"{' / '.join(f'{v:.1f}' for v in np.percentile(near, [10, 50, 90]))}")
    if max_wins:
        lines.append(f"max: share of (cell, channel) on partner-only objects where a partner's map wins the max: "
                     f"mean {np.mean(max_wins):.2f}")
    return {"text": "\n".join(lines), "tally": {"|".join(k): v for k, v in tally.counts.items()}}


YAW_BINS = ((0, 15), (15, 75), (75, 105), (105, 181))


def _yaw_errors(detections: Detections, gt_boxes: np.ndarray, out: list) -> None:
    """For each box, the yaw error (degrees, modulo 180) of the detection scored >= 0.3 nearest to it, when its
    centre lies within 1.5 m; appends None when there is none."""
    boxes = detections.boxes[detections.scores >= RECALL_MIN_SCORE]
    for box in gt_boxes:
        distance = np.hypot(*(boxes[:, :2] - box[:2]).T) if len(boxes) else np.zeros(0)
        if not len(distance) or distance.min() >= 1.5:
            out.append(None)
            continue
        error = (boxes[int(np.argmin(distance)), 6] - box[6]) % np.pi
        out.append(float(np.degrees(min(error, np.pi - error))))


def _yaw_study(detector, encoding, layout, group, tally, yaw_errors) -> None:
    """Every vehicle in both ranges that partner j sees (not only the partner-only ones): found by the head
    on j's local map warped alone into the ego's grid, and by j's own boxes moved by the pose, by the
    partners' relative yaw (a warp rotates the map's cells, not what its channels encode about direction)."""
    config = detector.config
    for j in range(1, len(group)):
        sees = layout.num_points[:, group[j]] > 0
        sees &= layout.ids != layout.cav_object_ids[group[0]]
        gt_boxes = transform_boxes(layout.boxes[sees], np.linalg.inv(layout.poses[group[0]]))
        in_partner_range = config.in_range(transform_boxes(layout.boxes[sees], np.linalg.inv(layout.poses[group[j]])))
        inside = config.in_range(gt_boxes) & in_partner_range & (layout.classes[sees] == 0)
        gt_boxes = gt_boxes[inside]
        if not len(gt_boxes):
            continue
        gt_labels = np.zeros(len(gt_boxes), np.int64)
        transform = relative(layout.poses[group[0]], layout.poses[group[j]])
        yaw = abs(np.degrees(np.arctan2(transform[1, 0], transform[0, 0])))
        bin_name = next(f"{lo}-{min(hi, 180)} deg" for lo, hi in YAW_BINS if lo <= yaw < hi)
        moved = encoding.ego_detections[j]
        late = Detections(transform_boxes(moved.boxes, transform), moved.scores, moved.labels)
        tally.add(("max", f"yaw study, relative yaw {bin_name}: partner's boxes moved", "partner sees"),
                  found(late, gt_boxes, gt_labels, config))
        if bin_name.startswith("75"):
            _yaw_errors(late, gt_boxes, yaw_errors["boxes moved"])
            _yaw_errors(partner_alone(detector, encoding, j, encoding.local, False), gt_boxes,
                        yaw_errors["warped local map"])
        for nearest in (False, True):
            dets = partner_alone(detector, encoding, j, encoding.local, nearest)
            tally.add(("max", f"yaw study, relative yaw {bin_name}: partner's local map, "
                              f"{'nearest' if nearest else 'bilinear'} warp", "partner sees"),
                      found(dets, gt_boxes, gt_labels, config))


def phase_1b_gradients(detector, frame) -> str:
    """Gradient norms of the compressor's weights from one training loss with the ego alone (phase 1b's
    ``--max-cav 1``) and with its whole group."""
    import copy

    from perception.datasets.samples import build_sample

    model = copy.deepcopy(detector).float().train()
    layout = SceneLayout.from_frame(frame)
    group = fixed_group(layout, model.config.max_cav, model.config.communication_range)
    parts = []
    for members in (group[:1], group):
        model.zero_grad(set_to_none=True)
        model.loss([build_sample(frame, members, model.config)])["loss"].backward()
        grad = model.compressor.encoder[0].weight.grad
        parts.append(f"{len(members)} CAV(s): {'no gradient' if grad is None else f'{float(grad.norm()):.3f}'}")
    return "max: gradient norm of the compressor's encoder weight from the training loss, " + ", ".join(parts)


def compressor_norms(detectors) -> str:
    """Norms of the compressor's 1x1 weights, shipped against PyTorch's default initialisation."""
    from perception.models.detector import CooperativeDetector

    torch.manual_seed(0)
    fresh = CooperativeDetector("lite", "max").state_dict()
    keys = ("compressor.encoder.0.weight", "compressor.decoder.0.weight")
    shipped = {k: {n: round(float(d.state_dict()[k].float().norm()), 2) for n, d in detectors.items()
                   if d.compressor is not None} for k in keys}
    return "; ".join(f"{k} norm: shipped {shipped[k]}, a fresh initialisation {float(fresh[k].norm()):.2f}"
                     for k in keys)


def _kept_rows(layout, group, config) -> np.ndarray:
    """(M,) bool: the world objects that make up the cropped group ground truth, in its order."""
    keep = (layout.num_points[:, list(group)].sum(axis=1) > 0) & (layout.ids != layout.cav_object_ids[group[0]])
    boxes = transform_boxes(layout.boxes[keep], np.linalg.inv(layout.poses[group[0]]))
    rows = np.flatnonzero(keep)[config.in_range(boxes)]
    out = np.zeros(len(layout.ids), bool)
    out[rows] = True
    return out


def _cada_weights(detector, encoding, partners):
    """C-AdaFusion's excitation weight per slot for the ego with ``partners``."""
    plan = plan_slots(detector.config, encoding, [Request(0, {j: "full" for j in partners})])
    stack, mask = fusion_stack(plan, encoding.local, encoding.received)
    from perception.models.fusion.c3d import pad_slots

    x = pad_slots(stack, mask, detector.fusion.max_cav)
    squeezed = torch.cat([x.mean(dim=(2, 3, 4)), x.amax(dim=(2, 3, 4))], dim=1)
    return detector.fusion.excite(squeezed)[0].numpy()


def _max_share(detector, encoding, partners, box) -> float:
    """Share of (cell, channel) pairs inside ``box`` (ego frame) where some partner's map is above the ego's."""
    plan = plan_slots(detector.config, encoding, [Request(0, {j: "full" for j in partners})])
    stack, mask = fusion_stack(plan, encoding.local, encoding.received)
    if encoding.map_frames is not None:  # the ego's grid is in its map frame
        box = to_map_frame(np.asarray(box, np.float64).reshape(1, 7), encoding.map_frames[0])[0]
    x_min, y_min, _, x_max, y_max, _ = detector.config.point_range
    h, w = stack.shape[-2:]
    col = int((box[0] - x_min) / (x_max - x_min) * w)
    row = int((box[1] - y_min) / (y_max - y_min) * h)
    patch = stack[0, :, :, max(row - 2, 0):row + 3, max(col - 2, 0):col + 3]
    valid = mask[0, :, max(row - 2, 0):row + 3, max(col - 2, 0):col + 3]
    others = patch[1:].masked_fill(~valid[1:, None], -np.inf).amax(0)
    return float((others > patch[0]).float().mean())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", default=["late", "early", *INTERMEDIATE])
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--frames", type=int, default=30, help="frames per episode")
    parser.add_argument("--seed", type=int, default=10000)
    parser.add_argument("--data", help="a recording instead of live traffic")
    parser.add_argument("--max-frames", type=int)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--checkpoint", action="append", default=[], metavar="MODEL=PATH",
                        help="study the checkpoint PATH as MODEL instead of the shipped lite-MODEL (repeatable)")
    parser.add_argument("--json", help="write the counts here")
    args = parser.parse_args(argv)
    checkpoints = dict(item.split("=", 1) for item in args.checkpoint)
    unknown = sorted(set(checkpoints) - set(args.models))
    if unknown or any("=" not in item for item in args.checkpoint):
        parser.error(f"--checkpoint takes MODEL=PATH for a model of --models, got {args.checkpoint}")
    frames = (recorded_frames(args.data, args.max_frames) if args.data
              else highway_frames(args.episodes, args.frames, args.seed))
    result = run(frames, args.models, args.threads, checkpoints)
    print(result["text"])
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
