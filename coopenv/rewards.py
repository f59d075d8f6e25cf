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
from perception.boxes import bev_iou_elementwise64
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
    overhead for the few receivers of a step. The F1 family matches greedily -- each frame's detections in
    descending score order, each taking the remaining ground-truth box of its class with the highest BEV IoU
    (the first of equal ones), a hit when that IoU reaches the threshold -- so only the pairs at or above the
    threshold can decide anything: the receivers are laid out together and matched on those pairs alone, their
    IoUs from one call. AP goes to ``qualities``."""
    threshold = float(iou_threshold)
    if measure == "ap" or not 0.0 < threshold <= 1.0 or not detections:
        return qualities(detections, ground_truth, measure, iou_threshold, score_threshold)
    n = len(detections)
    scores = np.concatenate([np.asarray(d.scores, dtype=np.float64).reshape(-1) for d in detections])
    frame = np.repeat(np.arange(n), [len(d.scores) for d in detections])
    keep = np.flatnonzero(scores >= score_threshold)
    order = keep[np.lexsort((-scores[keep], frame[keep]))]  # frame by frame, each by descending score (stable)
    kept = np.bincount(frame[keep], minlength=n).tolist()
    gt_frame = np.repeat(np.arange(n), [len(labels) for _, labels in ground_truth])
    tp = [0] * n
    if len(order) and len(gt_frame):
        labels = np.concatenate([np.asarray(d.labels, dtype=np.int64).reshape(-1) for d in detections])[order]
        gt_labels = np.concatenate([np.asarray(labels, dtype=np.int64).reshape(-1) for _, labels in ground_truth])
        rank, gt = np.nonzero((frame[order][:, None] == gt_frame[None, :]) & (labels[:, None] == gt_labels[None, :]))
        if len(rank):
            boxes = np.concatenate([np.asarray(d.boxes, dtype=np.float64).reshape(-1, 7) for d in detections])
            gt_boxes = np.concatenate([np.asarray(b, dtype=np.float64).reshape(-1, 7) for b, _ in ground_truth])
            # The pairwise IoU perception.metrics matches on (its inputs are the backend's finite boxes).
            iou = bev_iou_elementwise64(boxes[order[rank]], gt_boxes[gt])
            hits = np.flatnonzero(iou >= threshold)
            tp = _greedy_hits(rank[hits], gt[hits], iou[hits], frame[order], len(gt_frame), n).tolist()
    return np.array([getattr(FrameQuality(tp=t, fp=d - t, fn=len(labels) - t), measure)
                     for t, d, (_, labels) in zip(tp, kept, ground_truth, strict=True)], dtype=np.float64)


@numba.njit(cache=True, nogil=True)
def _greedy_hits(rows, gts, values, owner, n_gt, n):  # pragma: no cover - compiled
    """(n,) true positives per frame: detection by detection (``rows`` ascending: rank order), each takes the
    remaining ground-truth box of its candidates (``gts``, in ground-truth order, with their IoUs ``values``, all
    at or above the threshold) with the highest IoU, the first of equal ones; ``owner`` is each row's frame."""
    tp = np.zeros(n, dtype=np.int64)
    taken = np.zeros(n_gt, dtype=np.bool_)
    k = 0
    while k < rows.shape[0]:
        row, chosen, top = rows[k], -1, -1.0
        while k < rows.shape[0] and rows[k] == row:
            if values[k] > top and not taken[gts[k]]:
                chosen, top = gts[k], values[k]
            k += 1
        if chosen >= 0:
            taken[chosen] = True
            tp[owner[row]] += 1
    return tp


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
