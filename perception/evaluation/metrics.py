"""Detection quality: average precision the way the cooperative-perception field reports it, and the
per-frame measures (precision, recall, F1) the environment rewards on.

Matching follows OpenCOOD's ``eval_utils``: within a frame and a class, detections in descending score
order each take the *remaining* ground-truth box of highest rotated BEV IoU; the detection is a true
positive when that IoU is at least the threshold (the box is then used up), otherwise a false positive.
:func:`greedy_match` is that rule, compiled, and the only matcher: AP, the per-frame measures, the recall of
:func:`matched_ground_truth` and the environment's step (:mod:`coopenv.quality`) all call it.
AP is VOC2010 all-point interpolation. ``sort="global"`` ranks all detections of a class by score before
accumulating (the standard VOC way); ``sort="frame"`` concatenates frames in the order they were added,
each in score order, which is OpenCOOD's default and the OPV2V paper's numbers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numba
import numpy as np
import torch

from perception.utils.boxes import as_box_tensor, bev_iou_pair64

__all__ = ["APEvaluator", "FrameQuality", "frame_quality", "frame_qualities", "greedy_match", "voc_ap",
           "format_ap_table", "matched_ground_truth"]


def voc_ap(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC2010 all-point AP: precision made monotone from the right, summed over the recall steps."""
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(np.sum((mrec[steps] - mrec[steps - 1]) * mpre[steps]))


@dataclass(frozen=True)
class _Frame:
    pred_boxes: np.ndarray  # (D, 7), in descending score order
    pred_scores: np.ndarray  # (D,)
    pred_labels: np.ndarray  # (D,) int64
    gt_boxes: np.ndarray  # (G, 7)
    gt_labels: np.ndarray  # (G,) int64


def _boxes(value, name: str) -> np.ndarray:
    """(N, 7) float64 boxes, validated (shape, finiteness, non-negative sizes)."""
    if isinstance(value, torch.Tensor):
        return as_box_tensor(value, name, torch.float64).cpu().numpy()
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric array, got {type(value).__name__}") from error
    if array.size == 0:
        return array.reshape(0, 7)
    if array.ndim != 2 or array.shape[1] != 7:
        raise ValueError(f"{name} must have shape (N, 7), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    if (array[:, 3:6] < 0).any():
        raise ValueError(f"{name} has negative sizes (l, w, h must be >= 0)")
    return array


def _validated_frame(pred_boxes, pred_scores, gt_boxes, pred_labels, gt_labels) -> _Frame:
    boxes = _boxes(pred_boxes, "pred_boxes")
    gts = _boxes(gt_boxes, "gt_boxes")
    scores = _vector(pred_scores, "pred_scores", len(boxes), np.float64)
    if not np.all(np.isfinite(scores)):
        raise ValueError("pred_scores contains NaN or infinite values")
    plabels = np.zeros(len(boxes), np.int64) if pred_labels is None else _labels(pred_labels, "pred_labels",
                                                                               len(boxes))
    glabels = np.zeros(len(gts), np.int64) if gt_labels is None else _labels(gt_labels, "gt_labels", len(gts))
    order = np.argsort(-scores, kind="stable")
    return _Frame(boxes[order], scores[order], plabels[order], gts, glabels)


def _vector(value, name: str, length: int, dtype) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric array") from error
    if array.size == 0 and length == 0:
        return array.reshape(0)
    if array.shape != (length,):
        raise ValueError(f"{name} must have shape ({length},), got {array.shape}")
    return array


def _labels(value, name: str, length: int) -> np.ndarray:
    raw = value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
    if raw.dtype.kind in "iu" and raw.shape == (length,):
        if (raw < 0).any():
            raise ValueError(f"{name} must hold non-negative integer class ids")
        return raw.astype(np.int64, copy=False)
    array = _vector(value, name, length, np.float64)
    if not np.all(np.isfinite(array)) or np.any(array != np.round(array)) or np.any(array < 0):
        raise ValueError(f"{name} must hold non-negative integer class ids")
    return array.astype(np.int64)


def _check_threshold(value: float, name: str) -> float:
    value = float(value)
    if not 0.0 < value <= 1.0:
        raise ValueError(f"{name} must be in (0, 1], got {value}")
    return value


@numba.njit(cache=True, nogil=True)
def greedy_match(boxes, scores, labels, counts, gt_boxes, gt_labels, gt_counts, thresholds
                 ):  # pragma: no cover - compiled
    """(T, N) index into ``gt_boxes`` of the box each detection takes, -1 for none, under each row of
    ``thresholds`` (T, N): the IoU in (0, 1] detection k needs, ``inf`` to keep it out.

    Frames lie one after another: ``counts[f]`` detections (N in all) and ``gt_counts[f]`` ground-truth boxes
    each. Per frame, detections in descending score order (the first of equal scores first) each take the
    untaken ground-truth box of its class with the highest BEV IoU at or above its threshold (the first of
    equal ones). Compiled, for float64 boxes (N, 7), (G, 7) and scores, int64 labels and counts, checked by
    the callers (finite boxes, sizes >= 0). An IoU is computed when a detection first looks at an untaken box
    of its class, and kept for the other rows of ``thresholds``."""
    matches = np.full((thresholds.shape[0], boxes.shape[0]), -1, dtype=np.int64)
    polygon, clipped, corners = np.empty((16, 2)), np.empty((16, 2)), np.empty((4, 2))
    start = gt_start = 0
    for f in range(counts.shape[0]):
        stop, gt_stop = start + counts[f], gt_start + gt_counts[f]
        width = gt_stop - gt_start
        if stop > start and width > 0:
            iou = np.full((stop - start, width), np.nan)
            taken = np.zeros(width, dtype=np.bool_)
            order = np.argsort(-scores[start:stop], kind="mergesort") + start
            for t in range(thresholds.shape[0]):
                taken[:] = False
                for r in order:
                    threshold = thresholds[t, r]
                    if threshold > 1.0:
                        continue
                    chosen, top = -1, -1.0
                    for g in range(width):
                        if taken[g] or labels[r] != gt_labels[gt_start + g]:
                            continue
                        value = iou[r - start, g]
                        if np.isnan(value):
                            value = bev_iou_pair64(boxes[r], gt_boxes[gt_start + g], polygon, clipped, corners)
                            iou[r - start, g] = value
                        if value >= threshold and value > top:
                            chosen, top = g, value
                    if chosen >= 0:
                        taken[chosen] = True
                        matches[t, r] = gt_start + chosen
        start, gt_start = stop, gt_stop
    return matches


def _match_frames(frames: Sequence[_Frame], thresholds_of: Mapping[int, Sequence[float]], n_thresholds: int
                  ) -> np.ndarray:
    """(T, N) true positives of the frames' detections, frame after frame (each in its score order); slots past
    a class's own thresholds, and classes without thresholds, are never true."""
    if not frames:
        return np.zeros((n_thresholds, 0), dtype=bool)
    labels = np.concatenate([f.pred_labels for f in frames])
    thresholds = np.full((n_thresholds, len(labels)), np.inf)
    for label, values in thresholds_of.items():
        mine = labels == label
        for t, value in enumerate(values):
            thresholds[t, mine] = value
    matches = greedy_match(np.concatenate([f.pred_boxes for f in frames]),
                           np.concatenate([f.pred_scores for f in frames]), labels,
                           np.array([len(f.pred_scores) for f in frames]),
                           np.concatenate([f.gt_boxes for f in frames]), np.concatenate([f.gt_labels for f in frames]),
                           np.array([len(f.gt_labels) for f in frames]), thresholds)
    return matches >= 0


class APEvaluator:
    """Average precision over many frames, per class and IoU threshold.

    ``iou_thresholds`` is a sequence applied to every class seen, or a mapping ``{label: thresholds}``
    that evaluates only those classes with their own thresholds (the AdaFusion paper scores vehicles,
    label 0, at 0.3 / 0.5 / 0.7 and pedestrians, label 1, at 0.1). Call :meth:`add` once per frame, then
    :meth:`result`. A frame with neither ground truth nor detections contributes nothing; a class that
    never has ground truth has no defined recall and reports ``NaN``.
    """

    def __init__(self, iou_thresholds: Sequence[float] | Mapping[int, Sequence[float]] = (0.3, 0.5, 0.7),
                 sort: str = "global"):
        if sort not in ("global", "frame"):
            raise ValueError(f"sort must be 'global' or 'frame', got {sort!r}")
        self.sort = sort
        if isinstance(iou_thresholds, Mapping):
            if not iou_thresholds:
                raise ValueError("iou_thresholds must name at least one class")
            self._per_class = {int(k): self._thresholds(v) for k, v in iou_thresholds.items()}
            self._default = None
        else:
            self._per_class = {}
            self._default = self._thresholds(iou_thresholds)
        self._frames: list[_Frame] = []

    @staticmethod
    def _thresholds(values: Sequence[float]) -> tuple[float, ...]:
        values = tuple(_check_threshold(v, "iou_thresholds") for v in np.atleast_1d(np.asarray(values)))
        if not values:
            raise ValueError("iou_thresholds must hold at least one threshold")
        return values

    def __len__(self) -> int:
        return len(self._frames)

    def reset(self) -> None:
        """Forget every frame added so far."""
        self._frames.clear()

    def add(self, pred_boxes, pred_scores, gt_boxes, pred_labels=None, gt_labels=None) -> None:
        """Record one frame: detections ``(D, 7)`` with scores ``(D,)`` and ground truth ``(G, 7)``, all in
        the same frame of reference; labels default to class 0."""
        self._frames.append(_validated_frame(pred_boxes, pred_scores, gt_boxes, pred_labels, gt_labels))

    def labels(self) -> list[int]:
        """The classes :meth:`result` reports."""
        if self._default is None:
            return sorted(self._per_class)
        seen: set[int] = set()
        for f in self._frames:
            seen.update(np.unique(f.pred_labels).tolist())
            seen.update(np.unique(f.gt_labels).tolist())
        return sorted(seen) or [0]

    def result(self) -> dict[int, dict[float, float]]:
        """``{label: {iou_threshold: AP}}`` with AP in [0, 1]; NaN for a class without ground truth."""
        labels = self.labels()
        thresholds_of = {label: self._per_class.get(label, self._default) for label in labels}
        n_thresholds = max(len(v) for v in thresholds_of.values())
        tp = _match_frames(self._frames, thresholds_of, n_thresholds)
        if self._frames:
            scores = np.concatenate([f.pred_scores for f in self._frames])
            pred_labels = np.concatenate([f.pred_labels for f in self._frames])
            gt_labels = np.concatenate([f.gt_labels for f in self._frames])
        else:
            scores, pred_labels, gt_labels = np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64)

        result: dict[int, dict[float, float]] = {}
        for label in labels:
            mine = np.flatnonzero(pred_labels == label)
            if self.sort == "global":
                mine = mine[np.argsort(-scores[mine], kind="stable")]
            n_gt = int(np.sum(gt_labels == label))
            result[label] = {}
            for t, threshold in enumerate(thresholds_of[label]):
                result[label][threshold] = self._ap(tp[t, mine], n_gt)
        return result

    @staticmethod
    def _ap(tp: np.ndarray, n_gt: int) -> float:
        if n_gt == 0:
            return math.nan
        if tp.size == 0:
            return 0.0
        tp_cum = np.cumsum(tp)
        fp_cum = np.cumsum(~tp)
        return voc_ap(tp_cum / n_gt, tp_cum / (tp_cum + fp_cum))


@dataclass(frozen=True)
class FrameQuality:
    """Counts and rates of one frame's detections against its ground truth at one IoU threshold.

    Rates with an empty denominator are 1: no detections means no false alarms (precision 1), no ground
    truth means nothing missed (recall 1), and both empty is a perfect frame (F1 1).
    """

    tp: int
    fp: int
    fn: int

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 1.0

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else 1.0

    @property
    def f1(self) -> float:
        denominator = 2 * self.tp + self.fp + self.fn
        return 2 * self.tp / denominator if denominator else 1.0


def frame_quality(pred_boxes, gt_boxes, iou_threshold: float = 0.5, pred_scores=None, pred_labels=None,
                  gt_labels=None) -> FrameQuality:
    """Match one frame's detections to ground truth (same rule as :class:`APEvaluator`; detections in
    score order when scores are given, else in the order given) and count TP, FP and FN."""
    return frame_qualities([(pred_boxes, pred_scores, gt_boxes, pred_labels, gt_labels)], iou_threshold)[0]


def frame_qualities(frames: Sequence[tuple], iou_threshold: float = 0.5) -> list[FrameQuality]:
    """:func:`frame_quality` of many frames at once, each ``(pred_boxes, pred_scores, gt_boxes, pred_labels,
    gt_labels)`` (scores and labels may be None); one compiled matching pass for all of them."""
    threshold = _check_threshold(iou_threshold, "iou_threshold")
    validated = []
    for pred_boxes, pred_scores, gt_boxes, pred_labels, gt_labels in frames:
        n = len(pred_boxes) if hasattr(pred_boxes, "__len__") else 0
        scores = np.zeros(n) if pred_scores is None else pred_scores
        validated.append(_validated_frame(pred_boxes, scores, gt_boxes, pred_labels, gt_labels))
    labels = set()
    for f in validated:
        labels.update(f.pred_labels.tolist())
        labels.update(f.gt_labels.tolist())
    tp = _match_frames(validated, {label: (threshold,) for label in labels}, 1)[0]
    counts = [len(f.pred_scores) for f in validated]
    hits = np.bincount(np.repeat(np.arange(len(validated)), counts)[tp], minlength=len(validated)).tolist()
    return [FrameQuality(tp=n_tp, fp=n - n_tp, fn=len(f.gt_labels) - n_tp)
            for f, n, n_tp in zip(validated, counts, hits, strict=True)]


def format_ap_table(result: Mapping[int, Mapping[float, float]], class_names: Mapping[int, str] | None = None,
                    title: str | None = None) -> str:
    """A Markdown table of :meth:`APEvaluator.result`, AP in percent."""
    names = {0: "vehicle", 1: "pedestrian"} if class_names is None else class_names
    lines = [title, ""] if title else []
    lines += ["| class | IoU | AP (%) |", "| --- | --- | --- |"]
    for label, per_threshold in result.items():
        for threshold, ap in per_threshold.items():
            shown = "n/a (no ground truth)" if math.isnan(ap) else f"{100 * ap:.2f}"
            lines.append(f"| {names.get(label, label)} | {threshold:g} | {shown} |")
    return "\n".join(lines)


def matched_ground_truth(pred_boxes, pred_scores, gt_boxes, pred_labels=None, gt_labels=None,
                         iou_threshold: float | Mapping[int, float] = 0.5, min_score: float = 0.0) -> np.ndarray:
    """(G,) bool: which ground-truth boxes of one frame a detection scored at least ``min_score`` finds, with
    the matching rule of :class:`APEvaluator` (detections in descending score order, each taking the remaining
    box of its class with the highest rotated BEV IoU, a hit when that IoU reaches the threshold).
    ``iou_threshold`` is one value or ``{label: value}`` (classes left out are never matched). Recall on any
    subset of the ground truth (objects only a partner sees, say) is the mean of this over the subset."""
    frame = _validated_frame(pred_boxes, pred_scores, gt_boxes, pred_labels, gt_labels)
    if isinstance(iou_threshold, Mapping):
        of_class = {int(k): _check_threshold(v, "iou_threshold") for k, v in iou_threshold.items()}
        thresholds = np.array([of_class.get(int(label), np.inf) for label in frame.pred_labels])
    else:
        thresholds = np.full(len(frame.pred_labels), _check_threshold(iou_threshold, "iou_threshold"))
    thresholds[frame.pred_scores < float(min_score)] = np.inf
    matches = greedy_match(frame.pred_boxes, frame.pred_scores, frame.pred_labels, np.array([len(frame.pred_labels)]),
                           frame.gt_boxes, frame.gt_labels, np.array([len(frame.gt_labels)]), thresholds[None])[0]
    matched = np.zeros(len(frame.gt_labels), dtype=bool)
    matched[matches[matches >= 0]] = True
    return matched
