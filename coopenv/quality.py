"""Detection quality of each receiver, the number the reward's gain is made of.

Quality is measured on the ground truth in the receiver's range that some vehicle has a LiDAR point on
(the OPV2V convention): ``"f1"`` (default), ``"recall"`` or ``"precision"`` at a BEV IoU threshold of the
detections scored at least a score threshold (those a vehicle would act on: counting every low-score box
would make any partner's boxes look like false alarms, although they raise AP), or
``"ap"``, the frame's average precision (VOC all-point, the mean over the classes with ground truth; a frame
without ground truth scores 1 with no detections and 0 with any).
"""

from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np

from perception.evaluation.metrics import APEvaluator, FrameQuality, frame_qualities, greedy_match
from perception.models.head import Detections

__all__ = ["QUALITIES", "qualities", "step_qualities"]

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


def step_qualities(detections: list[Detections], ground_truth: list[tuple[np.ndarray, np.ndarray]],
                   measure: str, iou_threshold: float, score_threshold: float) -> np.ndarray:
    """:func:`qualities`, the same numbers (tests/coopenv/test_memo.py compares them), with less overhead for
    the few receivers of a step: their detections and ground truth laid out together, matched and counted in
    one compiled pass, without the argument checks. AP goes to ``qualities``."""
    threshold = float(iou_threshold)
    if measure == "ap" or not 0.0 < threshold <= 1.0 or not detections:
        return qualities(detections, ground_truth, measure, iou_threshold, score_threshold)
    gt_counts = np.array([len(labels) for _, labels in ground_truth], dtype=np.int64)
    tp, kept = _step_counts(
        np.concatenate([np.asarray(d.boxes, dtype=np.float64).reshape(-1, 7) for d in detections]),
        np.concatenate([np.asarray(d.scores, dtype=np.float64).reshape(-1) for d in detections]),
        np.concatenate([np.asarray(d.labels, dtype=np.int64).reshape(-1) for d in detections]),
        np.array([len(d.scores) for d in detections], dtype=np.int64),
        np.concatenate([np.asarray(b, dtype=np.float64).reshape(-1, 7) for b, _ in ground_truth]),
        np.concatenate([np.asarray(labels, dtype=np.int64).reshape(-1) for _, labels in ground_truth]), gt_counts,
        float(score_threshold), threshold)
    return np.array([getattr(FrameQuality(tp=t, fp=k - t, fn=g - t), measure)
                     for t, k, g in zip(tp.tolist(), kept.tolist(), gt_counts.tolist(), strict=True)],
                    dtype=np.float64)


@numba.njit(cache=True, nogil=True)
def _step_counts(boxes, scores, labels, counts, gt_boxes, gt_labels, gt_counts, score_threshold, iou_threshold
                 ):  # pragma: no cover - compiled
    """(n,) true positives and (n,) detections scored at least ``score_threshold`` of n frames laid out one after
    another, matched by :func:`~perception.evaluation.metrics.greedy_match` at ``iou_threshold``."""
    thresholds = np.full((1, scores.shape[0]), np.inf)
    for k in range(scores.shape[0]):
        if scores[k] >= score_threshold:
            thresholds[0, k] = iou_threshold
    matches = greedy_match(boxes, scores, labels, counts, gt_boxes, gt_labels, gt_counts, thresholds)
    tp = np.zeros(counts.shape[0], dtype=np.int64)
    kept = np.zeros(counts.shape[0], dtype=np.int64)
    start = 0
    for f in range(counts.shape[0]):
        for k in range(start, start + counts[f]):
            kept[f] += thresholds[0, k] <= 1.0
            tp[f] += matches[0, k] >= 0
        start += counts[f]
    return tp, kept


def _frame_ap(detections: Detections, gt_boxes: np.ndarray, gt_labels: np.ndarray, iou_threshold: float) -> float:
    if len(gt_labels) == 0:
        return 1.0 if len(detections) == 0 else 0.0
    evaluator = APEvaluator(iou_thresholds={int(c): (iou_threshold,) for c in np.unique(gt_labels)})
    evaluator.add(detections.boxes, detections.scores, gt_boxes, detections.labels, gt_labels)
    return float(np.mean([per[iou_threshold] for per in evaluator.result().values()]))
