"""The SSD-style anchor head: anchors per class and yaw at every cell of the BEV map, target assignment
with rotated BEV IoU, the box coder, the 1x1 classification and regression convolutions, and decoding
(score threshold, top-k, rotated NMS per class).

Layouts: the head's outputs are ``cls (B, A, H, W)`` and ``reg (B, 7 A, H, W)``; flattened they follow
the anchors' order ``(H, W, A)``, with anchor ``a`` of a cell the ``a``-th (class, yaw) pair of the config.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from perception.models.config import DetectorConfig
from perception.utils.boxes import _bev_iou_pairs, _pair_indices, nms

__all__ = ["AnchorGrid", "AnchorHead", "BoxCoder", "Detections", "assign_targets", "assign_weighted_targets",
           "decode_detections"]


@dataclass
class Detections:
    """Boxes (K, 7) in the receiver's sensor frame, scores (K,), class labels (K,), as numpy arrays."""

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)

    @classmethod
    def empty(cls) -> Detections:
        return cls(np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64))


class AnchorGrid:
    """Anchors at every cell centre of the output map: (H * W * A, 7) boxes and (H * W * A,) labels."""

    def __init__(self, config: DetectorConfig, feature_size: tuple[int, int] | None = None):
        x_min, y_min, _, x_max, y_max, _ = config.point_range
        rows, cols = config.feature_size if feature_size is None else feature_size
        step_x, step_y = (x_max - x_min) / cols, (y_max - y_min) / rows
        xs = x_min + (np.arange(cols) + 0.5) * step_x
        ys = y_min + (np.arange(rows) + 0.5) * step_y
        per_cell = [(a.label, a.size, a.z, yaw) for a in config.anchors for yaw in a.yaws]
        grid_y, grid_x = np.meshgrid(ys, xs, indexing="ij")  # (H, W)
        anchors = np.zeros((rows, cols, len(per_cell), 7))
        anchors[..., 0] = grid_x[..., None]
        anchors[..., 1] = grid_y[..., None]
        for k, (_, size, z, yaw) in enumerate(per_cell):
            anchors[:, :, k, 2] = z
            anchors[:, :, k, 3:6] = size
            anchors[:, :, k, 6] = yaw
        self.boxes = anchors.reshape(-1, 7)
        self.labels = np.tile(np.array([label for label, *_ in per_cell], np.int64), rows * cols)
        self.per_cell = len(per_cell)
        self.thresholds = {a.label: (a.positive, a.negative) for a in config.anchors}
        self._tensors: dict[tuple[torch.device, torch.dtype], tuple[torch.Tensor, torch.Tensor]] = {}

    def __len__(self) -> int:
        return len(self.labels)

    def on(self, device: torch.device, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        """(boxes, labels) as tensors on ``device``, cached."""
        key = (torch.device(device), dtype)
        if key not in self._tensors:
            self._tensors[key] = (torch.as_tensor(self.boxes, dtype=dtype, device=device),
                                  torch.as_tensor(self.labels, device=device))
        return self._tensors[key]


class BoxCoder:
    """OpenCOOD's residual coding: dx, dy over the anchor's BEV diagonal, dz over its height, log size
    ratios, and the raw yaw difference."""

    @staticmethod
    def encode(boxes: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        diagonal = torch.hypot(anchors[:, 3], anchors[:, 4])
        return torch.stack([
            (boxes[:, 0] - anchors[:, 0]) / diagonal,
            (boxes[:, 1] - anchors[:, 1]) / diagonal,
            (boxes[:, 2] - anchors[:, 2]) / anchors[:, 5],
            torch.log(boxes[:, 3] / anchors[:, 3]),
            torch.log(boxes[:, 4] / anchors[:, 4]),
            torch.log(boxes[:, 5] / anchors[:, 5]),
            boxes[:, 6] - anchors[:, 6],
        ], dim=1)

    @staticmethod
    def decode(deltas: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        diagonal = torch.hypot(anchors[..., 3], anchors[..., 4])
        return torch.stack([
            deltas[..., 0] * diagonal + anchors[..., 0],
            deltas[..., 1] * diagonal + anchors[..., 1],
            deltas[..., 2] * anchors[..., 5] + anchors[..., 2],
            torch.exp(deltas[..., 3].clamp(max=8.0)) * anchors[..., 3],
            torch.exp(deltas[..., 4].clamp(max=8.0)) * anchors[..., 4],
            torch.exp(deltas[..., 5].clamp(max=8.0)) * anchors[..., 5],
            deltas[..., 6] + anchors[..., 6],
        ], dim=-1)


def assign_targets(anchors: AnchorGrid, gt_boxes: torch.Tensor, gt_labels: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Labels (A,) -- 1 positive, 0 negative, -1 ignored -- and regression targets (A, 7) for one sample.

    Per class, with rotated BEV IoU: an anchor is positive when its IoU with a box of its class is above
    the class's ``positive`` threshold, or when it is that box's best anchor; negative when every IoU is
    below ``negative``; ignored in between. A positive regresses to its best box.
    """
    target, deltas, _ = _assign(anchors, gt_boxes, gt_labels)
    return target, deltas


def assign_weighted_targets(anchors: AnchorGrid, gt_boxes: torch.Tensor, gt_labels: torch.Tensor,
                            gt_weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`assign_targets` plus per-anchor loss weights (A,): a positive anchor takes the weight of the box
    it regresses to (``gt_weights`` (K,)), every other anchor 1 -- so that some objects (those only partners
    see) can count more in :func:`perception.training.loss.detection_loss`."""
    gt_weights = torch.as_tensor(gt_weights, dtype=gt_boxes.dtype, device=gt_boxes.device).reshape(-1)
    if len(gt_weights) != len(gt_boxes):
        raise ValueError(f"gt_weights has {len(gt_weights)} entries for {len(gt_boxes)} boxes")
    target, deltas, best_box = _assign(anchors, gt_boxes, gt_labels)
    weights = torch.ones(len(anchors), dtype=gt_boxes.dtype, device=gt_boxes.device)
    positive = target == 1
    weights[positive] = gt_weights[best_box[positive]]
    return target, deltas, weights


def _assign(anchors: AnchorGrid, gt_boxes: torch.Tensor, gt_labels: torch.Tensor
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`assign_targets`' labels and targets, and each anchor's box index (A,): the box a positive
    regresses to, else its best-overlapping box (-1: none)."""
    device = gt_boxes.device
    boxes, labels = anchors.on(device, gt_boxes.dtype)
    n = len(anchors)
    target = torch.zeros(n, dtype=torch.long, device=device)
    deltas = torch.zeros(n, 7, dtype=gt_boxes.dtype, device=device)
    best_box = torch.full((n,), -1, dtype=torch.long, device=device)
    if len(gt_boxes) == 0:
        return target, deltas, best_box
    i, j = _pair_indices(boxes, gt_boxes)
    same = labels[i] == gt_labels[j]
    i, j = i[same], j[same]
    iou = _bev_iou_pairs(boxes[i], gt_boxes[j])
    # Best box per anchor (max IoU and its index), over the sparse candidate pairs.
    best_iou = torch.zeros(n, dtype=iou.dtype, device=device).scatter_reduce(0, i, iou, "amax")
    is_best = (iou == best_iou[i]) & (iou > 0)
    best_box[i[is_best]] = j[is_best]

    positive_thr = torch.tensor([anchors.thresholds[int(c)][0] for c in range(len(anchors.thresholds))],
                                dtype=iou.dtype, device=device)[labels]
    negative_thr = torch.tensor([anchors.thresholds[int(c)][1] for c in range(len(anchors.thresholds))],
                                dtype=iou.dtype, device=device)[labels]
    positive = best_iou > positive_thr
    # Each box's best anchor is positive, whatever its IoU.
    best_per_box = torch.zeros(len(gt_boxes), dtype=iou.dtype, device=device).scatter_reduce(0, j, iou, "amax")
    forced = (iou == best_per_box[j]) & (iou > 0)
    positive[i[forced]] = True
    best_box[i[forced]] = j[forced]
    target[(best_iou >= negative_thr) & ~positive] = -1
    target[positive] = 1
    deltas[positive] = BoxCoder.encode(gt_boxes[best_box[positive]], boxes[positive])
    return target, deltas, best_box


class AnchorHead(nn.Module):
    """Conv1x1 to one logit per anchor and Conv1x1 to 7 residuals per anchor. The logits start at the
    focal-loss prior (every anchor 1% likely), so an untrained head neither floods NMS nor the loss."""

    def __init__(self, in_channels: int, anchors_per_cell: int, prior: float = 0.01):
        super().__init__()
        self.cls = nn.Conv2d(in_channels, anchors_per_cell, 1)
        self.reg = nn.Conv2d(in_channels, 7 * anchors_per_cell, 1)
        nn.init.constant_(self.cls.bias, -float(np.log((1 - prior) / prior)))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.cls(x), self.reg(x)

    @staticmethod
    def flatten(cls: torch.Tensor, reg: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, A, H, W), (B, 7A, H, W) -> (B, H W A) logits and (B, H W A, 7) residuals."""
        b = cls.shape[0]
        return cls.permute(0, 2, 3, 1).reshape(b, -1), reg.permute(0, 2, 3, 1).reshape(b, -1, 7)


def decode_detections(logits: torch.Tensor, residuals: torch.Tensor, anchors: AnchorGrid,
                      config: DetectorConfig) -> Detections:
    """One sample's (A,) logits and (A, 7) residuals -> boxes above the score threshold, top-k by score,
    rotated NMS per class, at most ``max_detections``."""
    scores = torch.sigmoid(logits)
    keep = torch.nonzero(scores > config.score_threshold).flatten()
    if keep.numel() > config.nms_top_k:
        keep = keep[torch.topk(scores[keep], config.nms_top_k).indices]
    boxes, labels = anchors.on(logits.device, residuals.dtype)
    decoded = BoxCoder.decode(residuals[keep], boxes[keep])
    decoded[:, 6] = torch.remainder(decoded[:, 6] + np.pi, 2 * np.pi) - np.pi
    kept = nms(decoded, scores[keep], config.nms_threshold, labels=labels[keep])[:config.max_detections]
    return Detections(decoded[kept].detach().cpu().double().numpy(),
                      scores[keep][kept].detach().cpu().double().numpy(), labels[keep][kept].cpu().numpy())
