"""Detection-quality rewards: what a receiver's requests bought, minus what the bytes cost.

    reward = quality(fused) - quality(ego only) - cost_weight * bytes / budget - drop_penalty * dropped

Quality is measured on the ground truth in the receiver's range that some vehicle has a LiDAR point on
(the OPV2V convention): ``"f1"`` (default), ``"recall"`` or ``"precision"`` at a BEV IoU threshold of the
detections scored at least a score threshold (those a vehicle would act on: counting every low-score box
would make any partner's boxes look like false alarms, although they raise AP), or
``"ap"``, the frame's average precision (VOC all-point, the mean over the classes with ground truth; a frame
without ground truth scores 1 with no detections and 0 with any). With ``team`` every agent gets the mean.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from perception.head import Detections
from perception.metrics import APEvaluator, frame_qualities

__all__ = ["QUALITIES", "qualities", "rewards"]

QUALITIES = ("f1", "recall", "precision", "ap")


def qualities(detections: Sequence[Detections], ground_truth: Sequence[tuple[np.ndarray, np.ndarray]],
              measure: str = "f1", iou_threshold: float = 0.5, score_threshold: float = 0.0) -> np.ndarray:
    """(A,) quality of each receiver's detections against its ground truth ``(boxes, labels)``; F1, recall and
    precision count the detections scored at least ``score_threshold``, AP ranks all of them."""
    if measure not in QUALITIES:
        raise ValueError(f"quality must be one of {QUALITIES}, got {measure!r}")
    if measure == "ap":
        return np.array([_frame_ap(d, boxes, labels, iou_threshold)
                         for d, (boxes, labels) in zip(detections, ground_truth, strict=True)])
    kept = [d.scores >= score_threshold for d in detections]
    counts = frame_qualities([(d.boxes[k], d.scores[k], boxes, d.labels[k], labels)
                              for d, k, (boxes, labels) in zip(detections, kept, ground_truth, strict=True)],
                             iou_threshold)
    return np.array([getattr(q, measure) for q in counts], dtype=np.float64)


def _frame_ap(detections: Detections, gt_boxes: np.ndarray, gt_labels: np.ndarray, iou_threshold: float) -> float:
    if len(gt_labels) == 0:
        return 1.0 if len(detections) == 0 else 0.0
    evaluator = APEvaluator(iou_thresholds={int(c): (iou_threshold,) for c in np.unique(gt_labels)})
    evaluator.add(detections.boxes, detections.scores, gt_boxes, detections.labels, gt_labels)
    return float(np.mean([per[iou_threshold] for per in evaluator.result().values()]))


def rewards(fused: np.ndarray, alone: np.ndarray, taken_bytes: np.ndarray, budget: int, dropped: np.ndarray,
            cost_weight: float = 1.0, drop_penalty: float = 0.1, team: bool = False) -> np.ndarray:
    """(A,) rewards from each receiver's fused and ego-only quality, the bytes it took in and its dropped
    requests."""
    own = (np.asarray(fused, float) - np.asarray(alone, float) - cost_weight * np.asarray(taken_bytes, float) / budget
           - drop_penalty * np.asarray(dropped, float))
    return np.full_like(own, own.mean()) if team and len(own) else own
