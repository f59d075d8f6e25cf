"""Cooperative detection on live highway-env traffic: four connected vehicles at an intersection, each with
a 32-channel LiDAR; one receiver asks its partners for full maps, sparse maps or boxes, and is scored.

    python examples/cooperative_detection.py [--frames 3] [--detector lite-sada] [--warmup 20]

The detector is a shipped one (``python -m perception.models.pretrained verify`` lists them) or a checkpoint file,
trained on coop-synth: the pipeline is the field's, encode once per vehicle, fuse per receiver, evaluate.
An intermediate-fusion model gets one partner of each kind; the others ask every partner for what they fuse.
"""

from __future__ import annotations

import argparse

from coopenv.sources.highway import HighwaySource
from perception.evaluation.metrics import APEvaluator, format_ap_table
from perception.models.resolve import resolve_detector


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--detector", default="lite-sada", help="a shipped detector's name or a checkpoint file")
    parser.add_argument("--warmup", type=int, default=20, help="frames to let the traffic into the crossing")
    args = parser.parse_args(argv)

    source = HighwaySource("intersection", n_cavs=4, seed=0)
    detector = resolve_detector(args.detector)
    partners = {1: "full", 2: "sparse", 3: "boxes"} if detector.intermediate else None
    x_min, y_min, _, x_max, y_max, _ = detector.config.point_range
    evaluator = APEvaluator(iou_thresholds={0: (0.3, 0.5, 0.7), 1: (0.1,)})
    frame = source.reset()
    for _ in range(args.warmup):
        frame = source.step()
    for step in range(args.frames):
        ids = frame.cav_ids
        encoding = detector.encode([frame.cavs[i].points for i in ids], [frame.cavs[i].pose for i in ids])
        detections = detector.detect(encoding, receiver=0, partners=partners)
        gt_boxes, gt_classes, _ = frame.ground_truth(ids[0], (x_min, x_max), (y_min, y_max))
        evaluator.add(detections.boxes, detections.scores, gt_boxes, detections.labels, gt_classes)
        print(f"frame {step}: {len(detections)} detections, {len(gt_boxes)} objects in {ids[0]}'s range")
        frame = source.step()
    print(format_ap_table(evaluator.result(), title=f"\n{args.detector}, receiver {frame.cav_ids[0]}"))


if __name__ == "__main__":
    main()
