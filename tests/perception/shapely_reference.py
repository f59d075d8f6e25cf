"""Plain, independent implementations to check the vectorised ones against: shapely polygons and Python
loops, written the way OpenCOOD's ``eval_utils`` evaluates (one detection at a time). Also the baseline
of ``benchmarks/boxes.py``."""

from __future__ import annotations

import math

import numpy as np
import shapely


def polygons(boxes: np.ndarray) -> np.ndarray:
    """shapely polygons of (N, 7) boxes, corners computed here independently of perception.utils.boxes."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    out = []
    for x, y, _, length, width, _, yaw in boxes:
        c, s = math.cos(yaw), math.sin(yaw)
        corners = []
        for dx, dy in ((length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2),
                       (length / 2, -width / 2)):
            corners.append((x + c * dx - s * dy, y + s * dx + c * dy))
        out.append(shapely.Polygon(corners))
    return np.array(out, dtype=object)


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) BEV IoU with shapely's vectorised intersection."""
    pa, pb = polygons(a), polygons(b)
    if len(pa) == 0 or len(pb) == 0:
        return np.zeros((len(pa), len(pb)))
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    union = shapely.area(pa)[:, None] + shapely.area(pb)[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def nms(boxes: np.ndarray, scores: np.ndarray, threshold: float, labels=None) -> list[int]:
    """Greedy NMS, one box at a time, IoU from shapely."""
    order = sorted(range(len(scores)), key=lambda i: -scores[i])  # sorted() is stable
    pa = polygons(boxes)
    keep: list[int] = []
    for i in order:
        suppressed = False
        for k in keep:
            if labels is not None and labels[k] != labels[i]:
                continue
            union = pa[i].area + pa[k].area - pa[i].intersection(pa[k]).area
            if union > 0 and pa[i].intersection(pa[k]).area / union > threshold:
                suppressed = True
                break
        if not suppressed:
            keep.append(i)
    return keep


def match_frame(pred_boxes, pred_scores, gt_boxes, threshold: float) -> tuple[list[float], list[int]]:
    """OpenCOOD-style: detections in score order each take the remaining gt of highest IoU."""
    order = sorted(range(len(pred_scores)), key=lambda i: -pred_scores[i])
    det_polygons = polygons(pred_boxes)
    gt_polygons = list(polygons(gt_boxes))
    scores, tp = [], []
    for i in order:
        scores.append(float(pred_scores[i]))
        ious = [det_polygons[i].intersection(g).area / det_polygons[i].union(g).area for g in gt_polygons]
        if not gt_polygons or max(ious) < threshold:
            tp.append(0)
            continue
        tp.append(1)
        gt_polygons.pop(int(np.argmax(ious)))
    return scores, tp


def average_precision(frames, threshold: float, sort: str = "global") -> float:
    """AP over frames of (pred_boxes, pred_scores, gt_boxes), VOC2010 all-point, with Python lists."""
    scores, tp, n_gt = [], [], 0
    for pred_boxes, pred_scores, gt_boxes in frames:
        s, t = match_frame(pred_boxes, pred_scores, gt_boxes, threshold)
        scores += s
        tp += t
        n_gt += len(gt_boxes)
    if n_gt == 0:
        return math.nan
    if sort == "global":
        tp = [t for _, t in sorted(zip(scores, tp, strict=True), key=lambda pair: -pair[0])]
    rec, prec, hits = [], [], 0
    for k, t in enumerate(tp, start=1):
        hits += t
        rec.append(hits / n_gt)
        prec.append(hits / k)
    mrec = [0.0] + rec + [1.0]
    mpre = [0.0] + prec + [0.0]
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    return sum((mrec[i] - mrec[i - 1]) * mpre[i] for i in range(1, len(mrec)) if mrec[i] != mrec[i - 1])
