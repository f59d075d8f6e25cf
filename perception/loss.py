"""PointPillars' training loss: sigmoid focal loss on anchor scores and smooth-L1 on box residuals with
the sin-difference trick on yaw, both normalised by the number of positive anchors."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

__all__ = ["detection_loss", "focal_loss", "box_regression_loss"]


def focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0
               ) -> torch.Tensor:
    """Summed sigmoid focal loss over anchors whose target is 0 or 1 (targets -1 are ignored)."""
    valid = targets >= 0
    logits, positive = logits[valid], (targets[valid] == 1).to(logits.dtype)
    p = torch.sigmoid(logits)
    p_true = positive * p + (1 - positive) * (1 - p)
    weight = (positive * alpha + (1 - positive) * (1 - alpha)) * (1 - p_true).pow(gamma)
    return (weight * F.binary_cross_entropy_with_logits(logits, positive, reduction="none")).sum()


def box_regression_loss(residuals: torch.Tensor, targets: torch.Tensor, beta: float = 1.0 / 9.0) -> torch.Tensor:
    """Summed smooth-L1 over (P, 7) residuals of positive anchors; the yaw channel compares
    sin(pred) cos(target) with cos(pred) sin(target), so a box and its 180-degree turn cost the same."""
    pred_yaw, target_yaw = residuals[:, 6:7], targets[:, 6:7]
    pred = torch.cat([residuals[:, :6], torch.sin(pred_yaw) * torch.cos(target_yaw)], dim=1)
    target = torch.cat([targets[:, :6], torch.cos(pred_yaw) * torch.sin(target_yaw)], dim=1)
    return F.smooth_l1_loss(pred, target, beta=beta, reduction="sum")


def detection_loss(logits: torch.Tensor, residuals: torch.Tensor, labels: torch.Tensor, deltas: torch.Tensor,
                   cls_weight: float = 1.0, reg_weight: float = 2.0,
                   total: Callable[[torch.Tensor], torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """Loss of a batch: ``logits`` (B, A), ``residuals`` (B, A, 7), target ``labels`` (B, A) in {-1, 0, 1}
    and ``deltas`` (B, A, 7). Returns {"loss", "cls", "reg"}, each divided by the number of positives, or by
    ``total`` of it where given (data-parallel training: the count over every process's batch)."""
    positives = labels == 1
    count = positives.sum()
    normaliser = (count if total is None else total(count)).clamp_min(1).to(logits.dtype)
    cls = focal_loss(logits.reshape(-1), labels.reshape(-1)) / normaliser
    reg = box_regression_loss(residuals[positives], deltas[positives]) / normaliser
    return {"loss": cls_weight * cls + reg_weight * reg, "cls": cls, "reg": reg}
