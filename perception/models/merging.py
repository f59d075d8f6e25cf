"""Late and early fusion: what a receiver merges outside the network.

- Late: :func:`merge_boxes`, the partners' own detections moved into the receiver's frame, cropped to its
  view (:func:`in_view`) and merged with its own by NMS.
- Early: :func:`merged_cloud`, the partners' raw clouds (each without its own vehicle's points) moved into
  the receiver's frame and appended to its cloud, before encoding.

Functions of the preset (:class:`~perception.models.config.DetectorConfig`); the detector calls them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from perception.models.alignment import aligned
from perception.models.config import DetectorConfig
from perception.models.head import Detections
from perception.utils.boxes import bev_iou, nms
from perception.utils.geometry import relative, transform_boxes

__all__ = ["LateMerge", "BY_SCORE", "in_view", "merge_boxes", "merged_cloud"]


@dataclass(frozen=True)
class LateMerge:
    """How a receiver merges partners' boxes with its own: by score over all (OpenCOOD's NMS, the default) or
    ``own_first`` (a partner's box fills in what the receiver missed and never displaces what it found); with
    ``alignment_prior = (metres, degrees)``, the accuracy of partners' reported poses, each partner's boxes are
    first moved onto the receiver's detections of the objects both see (:mod:`perception.models.alignment`),
    which corrects the partner's pose (None: placed at the reported pose)."""

    own_first: bool = False
    alignment_prior: tuple[float, float] | None = None

    @property
    def aligns(self) -> bool:
        """Whether partners' boxes are moved onto the receiver's before merging."""
        return self.alignment_prior is not None and any(self.alignment_prior)


BY_SCORE = LateMerge()  # OpenCOOD's late fusion: every box by score, at its reported pose


def in_view(config: DetectorConfig, detections: Detections) -> Detections:
    """What a receiver reports: boxes centred inside its range and not on its own footprint (partners' maps and
    boxes show the receiver itself, which it never detects)."""
    b = detections.boxes
    keep = config.in_range(b) & ~config.on_own_vehicle(b)
    if keep.all():
        return detections
    return Detections(b[keep], detections.scores[keep], detections.labels[keep])


def merge_boxes(config: DetectorConfig, own: Detections,
                partners: Sequence[tuple[Detections, np.ndarray]], merge: LateMerge = BY_SCORE) -> Detections:
    """Late fusion: ``own`` detections and, per partner, its detections and its (4, 4) ``receiver_from_partner``
    transform; the partners' boxes are moved into the receiver's frame, those in its view kept, and all merged
    by NMS (at most ``max_detections``), as ``merge`` says. By score, as OpenCOOD merges; ``own_first``: the
    receiver's own boxes rank above every partner's, so a partner's box (placed with a reported pose, perhaps
    late) fills in what the receiver missed but never displaces what it found; an own box that a partner's
    overlaps (as NMS counts overlap) takes the higher of their scores, the partner's view confirming it;
    with an alignment prior each partner's boxes moved onto ``own`` first. Without partners, ``own`` as it is."""
    if not partners:
        return own
    parts = [own]
    for theirs, receiver_from_partner in partners:
        moved = transform_boxes(theirs.boxes, receiver_from_partner)
        seen = in_view(config, Detections(moved, theirs.scores, theirs.labels))
        parts.append(aligned(own, seen, receiver_from_partner[:2, 3], merge.alignment_prior) if merge.aligns
                     else seen)
    boxes = np.concatenate([d.boxes for d in parts])
    scores = np.concatenate([d.scores for d in parts])
    labels = np.concatenate([d.labels for d in parts])
    rank = scores
    if merge.own_first and len(own) and len(scores) > len(own):
        # Scores are at most 1: the own boxes first, each part in its score order.
        rank = np.concatenate([scores[:len(own)] + 2.0, scores[len(own):]])
        overlap = np.asarray(bev_iou(boxes[:len(own)], boxes[len(own):])) > config.nms_threshold
        overlap &= labels[:len(own), None] == labels[None, len(own):]
        confirmed = np.where(overlap, scores[None, len(own):], -np.inf).max(axis=1)
        scores = scores.copy()
        scores[:len(own)] = np.maximum(scores[:len(own)], confirmed)
    keep = nms(boxes, rank, config.nms_threshold, labels=labels)[:config.max_detections]
    return Detections(boxes[keep], scores[keep], labels[keep])


def merged_cloud(config: DetectorConfig, clouds: Sequence[torch.Tensor], poses: np.ndarray, receiver: int,
                 partners: Sequence[int]) -> torch.Tensor:
    """Early fusion: the receiver's cloud plus its partners' (each without its own vehicle's points), moved by
    the ``world_from_sensor`` ``poses`` into the receiver's frame."""
    parts = [clouds[receiver]]
    for p in partners:
        cloud = clouds[p]
        if config.own_vehicle is not None:
            cloud = cloud[~config.on_own_vehicle(cloud)]
        transform = torch.as_tensor(relative(poses[receiver], poses[p]), dtype=torch.float32, device=cloud.device)
        moved = cloud.clone()
        moved[:, :3] = cloud[:, :3] @ transform[:3, :3].T + transform[:3, 3]
        parts.append(moved)
    return torch.cat(parts)
