"""Pose correction from shared objects: a receiver moves a partner's boxes, placed with the partner's reported
(noisy) pose, onto its own detections of the same objects before merging them.

CoAlign (Lu et al., ICRA 2023) corrects relative poses from the objects both vehicles detect; this is its
box-level core for one partner, without the pose graph. Match the partner's boxes to the receiver's (per class,
Hungarian assignment on centre distance within ``max_distance`` metres); estimate the error of the partner's
reported pose, a shift (x, y) and a turn about the partner's position, as the maximum a posteriori of the
matched offsets (each centre measured to ``detection_std`` metres, weighted by its confidence) under the
pose's stated accuracy ``prior = (metres, degrees)`` (the standard deviations a sender reports with its pose,
as a V2X awareness message carries its position confidence); re-match once under the estimate and estimate
again. With few matches the prior keeps the correction small; with a zero prior there is none.

    correction = fit_correction(own, theirs, origin, prior=(0.2, 0.2))   # (4, 4), applied to theirs
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from perception.models.head import Detections
from perception.utils.geometry import transform_boxes_trusted

__all__ = ["aligned", "fit_correction", "correction_from_pairs", "match_centres", "DETECTION_STD"]

MAX_DISTANCE = 1.0  # metres between a partner's box and the receiver's for the same object
DETECTION_STD = 0.1  # metres: a confident box centre's error


def match_centres(own: Detections, theirs: Detections,
                  max_distance: float = MAX_DISTANCE) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(i, j)`` of ``own`` and ``theirs`` boxes that are the same object: one-to-one per class
    (Hungarian on centre distance), each pair within ``max_distance`` metres."""
    rows, cols = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    own_labels, their_labels = np.asarray(own.labels), np.asarray(theirs.labels)
    for label in np.intersect1d(own_labels, their_labels):
        i = np.flatnonzero(own_labels == label)
        j = np.flatnonzero(their_labels == label)
        distance = np.hypot(*(own.boxes[i, None, :2] - theirs.boxes[None, j, :2]).transpose(2, 0, 1))
        r, c = linear_sum_assignment(np.where(distance <= max_distance, distance, 1e6))
        close = distance[r, c] <= max_distance
        rows.append(i[r[close]])
        cols.append(j[c[close]])
    return np.concatenate(rows).astype(np.int64), np.concatenate(cols).astype(np.int64)


def correction_from_pairs(source: np.ndarray, target: np.ndarray, weights: np.ndarray, origin: np.ndarray,
                          prior: tuple[float, float], detection_std: float = DETECTION_STD) -> np.ndarray:
    """The (4, 4) correction (a turn about ``origin``, the partner's reported position, then a shift) that
    best maps a partner's (N, 2) matched centres ``source`` onto the receiver's ``target``: the maximum a
    posteriori of the linearised offsets, each of standard deviation ``detection_std / sqrt(weight)``, under a
    zero-mean Gaussian prior of ``prior = (metres, degrees)`` on the pose's error (a zero deviation fixes that
    part at zero)."""
    metres, degrees = prior
    lever = source - origin
    # offset_k = shift + turn * J lever_k, J the quarter turn: columns (shift x, shift y, turn)
    design = np.zeros((len(source), 2, 3))
    design[:, 0, 0] = design[:, 1, 1] = 1.0
    design[:, 0, 2], design[:, 1, 2] = -lever[:, 1], lever[:, 0]
    free = np.array([metres > 0, metres > 0, degrees > 0])
    estimate = np.zeros(3)
    if free.any():
        a = design[:, :, free].reshape(-1, int(free.sum()))
        w = np.repeat(np.asarray(weights, np.float64), 2) / detection_std ** 2
        b = (target - source).reshape(-1)
        precision = 1.0 / np.array([metres, metres, np.radians(degrees)])[free] ** 2
        estimate[free] = np.linalg.solve(a.T @ (w[:, None] * a) + np.diag(precision), a.T @ (w * b))
    c, s = np.cos(estimate[2]), np.sin(estimate[2])
    correction = np.eye(4)
    correction[:2, :2] = [[c, -s], [s, c]]
    correction[:2, 3] = origin - correction[:2, :2] @ origin + estimate[:2]
    return correction


def fit_correction(own: Detections, theirs: Detections, origin: np.ndarray, prior: tuple[float, float],
                   max_distance: float = MAX_DISTANCE, detection_std: float = DETECTION_STD) -> np.ndarray:
    """The (4, 4) motion that moves a partner's boxes ``theirs`` (in the receiver's frame, at the partner's
    reported pose, whose position there is ``origin``) onto the receiver's ``own`` detections of the same
    objects (see the module's docstring); the identity when they share none."""
    correction = np.eye(4)
    origin = np.asarray(origin, np.float64)[:2]
    if not len(own) or not len(theirs) or not any(prior):
        return correction
    for _ in range(2):  # match, estimate; re-match under the estimate, estimate again
        moved = Detections(transform_boxes_trusted(theirs.boxes, correction), theirs.scores, theirs.labels)
        i, j = match_centres(own, moved, max_distance)
        if not len(i):
            return np.eye(4)
        weights = np.minimum(own.scores[i], theirs.scores[j]).astype(np.float64)
        correction = correction_from_pairs(np.asarray(theirs.boxes[j, :2], np.float64),
                                           np.asarray(own.boxes[i, :2], np.float64), weights, origin, prior,
                                           detection_std)
    return correction


def aligned(own: Detections, theirs: Detections, origin: np.ndarray, prior: tuple[float, float]) -> Detections:
    """``theirs`` moved by :func:`fit_correction` onto ``own`` (both in the receiver's frame)."""
    correction = fit_correction(own, theirs, origin, prior)
    if np.array_equal(correction, np.eye(4)):
        return theirs
    boxes = transform_boxes_trusted(theirs.boxes, correction).astype(theirs.boxes.dtype)
    return Detections(boxes, theirs.scores, theirs.labels)
