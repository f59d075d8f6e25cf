"""Detection-quality rewards: what a receiver's requests bought, minus what the bytes cost.

A reward is a sum of named terms (highway-env's ``_rewards()`` convention: each term weighted by the
config key of the same role), computed from a step's :class:`Outcome`:

    gain     quality(fused) - quality(ego only)
    bytes    - cost_weight * bytes / budget       (default cost_weight 0: the budget is the constraint)
    dropped  - drop_penalty * dropped requests

Quality is measured on the ground truth in the receiver's range that some vehicle has a LiDAR point on
(the OPV2V convention): ``"f1"`` (default), ``"recall"`` or ``"precision"`` at a BEV IoU threshold of the
detections scored at least a score threshold (those a vehicle would act on: counting every low-score box
would make any partner's boxes look like false alarms, although they raise AP), or
``"ap"``, the frame's average precision (VOC all-point, the mean over the classes with ground truth; a frame
without ground truth scores 1 with no detections and 0 with any). With ``team`` every agent gets the mean.

A new term is one entry in :meth:`Reward.terms` (and its weight in the constructor); the environment puts
every term in ``infos[agent]["reward_terms"]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from perception._validate import non_negative_number
from perception.boxes import bev_iou_pair64
from perception.head import Detections
from perception.metrics import APEvaluator, FrameQuality, frame_qualities

__all__ = ["QUALITIES", "Outcome", "Reward", "qualities", "step_qualities", "rewards"]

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
    """:func:`qualities`, the same numbers (tests/coopenv/test_memo.py compares them), with less
    overhead for the few receivers of a step: the F1 family's greedy matching -- each frame's detections in
    descending score order, each taking the remaining ground-truth box of its class with the highest BEV IoU
    (the first of equal ones), a hit when that IoU reaches the threshold -- in one compiled pass over the
    receivers laid out together. AP goes to ``qualities``."""
    threshold = float(iou_threshold)
    if measure == "ap" or not 0.0 < threshold <= 1.0 or not detections:
        return qualities(detections, ground_truth, measure, iou_threshold, score_threshold)
    counts = np.array([len(d.scores) for d in detections], dtype=np.int64)
    gt_counts = np.array([len(labels) for _, labels in ground_truth], dtype=np.int64)
    tp, kept = _true_positives(
        np.concatenate([np.asarray(d.boxes, dtype=np.float64).reshape(-1, 7) for d in detections]),
        np.concatenate([np.asarray(d.scores, dtype=np.float64).reshape(-1) for d in detections]),
        np.concatenate([np.asarray(d.labels, dtype=np.int64).reshape(-1) for d in detections]), counts,
        np.concatenate([np.asarray(b, dtype=np.float64).reshape(-1, 7) for b, _ in ground_truth]),
        np.concatenate([np.asarray(labels, dtype=np.int64).reshape(-1) for _, labels in ground_truth]), gt_counts,
        float(score_threshold), threshold)
    return np.array([getattr(FrameQuality(tp=t, fp=k - t, fn=g - t), measure)
                     for t, k, g in zip(tp.tolist(), kept.tolist(), gt_counts.tolist(), strict=True)],
                    dtype=np.float64)


@numba.njit(cache=True, nogil=True)
def _true_positives(boxes, scores, labels, counts, gt_boxes, gt_labels, gt_counts, score_threshold, iou_threshold
                    ):  # pragma: no cover - compiled
    """(n,) true positives and (n,) detections scored at least ``score_threshold`` of n frames laid out one after
    another (``counts`` detections and ``gt_counts`` ground-truth boxes each): per frame, the kept detections in
    descending score order (the first of equal scores first), each taking the untaken ground-truth box of its
    class with the highest BEV IoU at or above ``iou_threshold`` (the first of equal ones)."""
    n = counts.shape[0]
    tp = np.zeros(n, dtype=np.int64)
    kept = np.zeros(n, dtype=np.int64)
    polygon, clipped, corners = np.empty((16, 2)), np.empty((16, 2)), np.empty((4, 2))
    start = gt_start = 0
    for f in range(n):
        stop, gt_stop = start + counts[f], gt_start + gt_counts[f]
        keep = np.flatnonzero(scores[start:stop] >= score_threshold) + start
        kept[f] = keep.shape[0]
        if keep.shape[0] and gt_stop > gt_start:
            taken = np.zeros(gt_stop - gt_start, dtype=np.bool_)
            for r in keep[np.argsort(-scores[keep], kind="mergesort")]:
                chosen, top = -1, -1.0
                for g in range(gt_start, gt_stop):
                    if labels[r] != gt_labels[g] or taken[g - gt_start]:
                        continue
                    iou = bev_iou_pair64(boxes[r], gt_boxes[g], polygon, clipped, corners)
                    if iou >= iou_threshold and iou > top:
                        chosen, top = g, iou
                if chosen >= 0:
                    taken[chosen - gt_start] = True
                    tp[f] += 1
        start, gt_start = stop, gt_stop
    return tp, kept


def _frame_ap(detections: Detections, gt_boxes: np.ndarray, gt_labels: np.ndarray, iou_threshold: float) -> float:
    if len(gt_labels) == 0:
        return 1.0 if len(detections) == 0 else 0.0
    evaluator = APEvaluator(iou_thresholds={int(c): (iou_threshold,) for c in np.unique(gt_labels)})
    evaluator.add(detections.boxes, detections.scores, gt_boxes, detections.labels, gt_labels)
    return float(np.mean([per[iou_threshold] for per in evaluator.result().values()]))


@dataclass(frozen=True)
class Outcome:
    """What one step's requests bought, one entry per live receiver: its quality with what it was served and
    alone, the bytes it took in (handshakes included), its budget and how many of its requests were dropped."""

    quality: np.ndarray
    quality_alone: np.ndarray
    bytes: np.ndarray
    budget: int
    dropped: np.ndarray


class Reward:
    """The default reward: the quality gain within the hard budget, an optional price on bytes
    (``cost_weight``, lambda, per budget spent; 0 by default, see docs/environment.md for the measurements
    behind it) and a penalty per dropped request; ``team`` gives every agent the mean. Subclass and extend
    :meth:`terms` to add a term; the environment takes an instance as ``reward=``."""

    def __init__(self, cost_weight: float = 0.0, drop_penalty: float = 0.1, team: bool = False):
        self.cost_weight = non_negative_number(cost_weight, "cost_weight")  # a negative price would pay for bytes
        self.drop_penalty = non_negative_number(drop_penalty, "drop_penalty")
        if not isinstance(team, bool | np.bool_):
            raise ValueError(f"team_reward must be True or False, got {team!r}")
        self.team = bool(team)

    def terms(self, outcome: Outcome) -> dict[str, np.ndarray]:
        """Each named term, (A,) per receiver, already weighted; the reward is their sum."""
        return {
            "gain": np.asarray(outcome.quality, float) - np.asarray(outcome.quality_alone, float),
            "bytes": -(self.cost_weight * np.asarray(outcome.bytes, float) / outcome.budget),
            "dropped": -(self.drop_penalty * np.asarray(outcome.dropped, float)),
        }

    def __call__(self, outcome: Outcome) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(A,) rewards and the terms they sum (with ``team``, each term is the team's mean)."""
        terms = self.terms(outcome)
        total = sum(terms.values())
        if self.team and len(total):
            return np.full_like(total, total.mean()), {name: np.full_like(t, t.mean()) for name, t in terms.items()}
        return total, terms

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(cost_weight={self.cost_weight}, drop_penalty={self.drop_penalty}, "
                f"team={self.team})")


def rewards(fused: np.ndarray, alone: np.ndarray, taken_bytes: np.ndarray, budget: int, dropped: np.ndarray,
            cost_weight: float = 0.0, drop_penalty: float = 0.1, team: bool = False) -> np.ndarray:
    """(A,) default rewards from each receiver's fused and ego-only quality, the bytes it took in and its
    dropped requests (:class:`Reward` without the terms)."""
    return Reward(cost_weight, drop_penalty, team)(Outcome(fused, alone, taken_bytes, budget, dropped))[0]
