"""PointPillars' training loss: sigmoid focal loss on anchor scores and smooth-L1 on box residuals with
the sin-difference trick on yaw, both normalised by the number of positive anchors."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

__all__ = ["detection_loss", "focal_loss", "box_regression_loss"]


def focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0,
               weights: torch.Tensor | None = None) -> torch.Tensor:
    """Summed sigmoid focal loss over anchors whose target is 0 or 1 (targets -1 are ignored), each anchor's
    term times its entry of ``weights`` (same shape as ``targets``) if given."""
    valid = targets >= 0
    logits, positive = logits[valid], (targets[valid] == 1).to(logits.dtype)
    p = torch.sigmoid(logits)
    p_true = positive * p + (1 - positive) * (1 - p)
    weight = (positive * alpha + (1 - positive) * (1 - alpha)) * (1 - p_true).pow(gamma)
    if weights is not None:
        weight = weight * weights[valid].to(weight.dtype)
    return (weight * F.binary_cross_entropy_with_logits(logits, positive, reduction="none")).sum()


def box_regression_loss(residuals: torch.Tensor, targets: torch.Tensor, beta: float = 1.0 / 9.0,
                        weights: torch.Tensor | None = None) -> torch.Tensor:
    """Summed smooth-L1 over (P, 7) residuals of positive anchors; the yaw channel compares
    sin(pred) cos(target) with cos(pred) sin(target), so a box and its 180-degree turn cost the same.
    ``weights`` (P,), if given, multiplies each anchor's seven terms."""
    pred_yaw, target_yaw = residuals[:, 6:7], targets[:, 6:7]
    pred = torch.cat([residuals[:, :6], torch.sin(pred_yaw) * torch.cos(target_yaw)], dim=1)
    target = torch.cat([targets[:, :6], torch.cos(pred_yaw) * torch.sin(target_yaw)], dim=1)
    if weights is None:
        return F.smooth_l1_loss(pred, target, beta=beta, reduction="sum")
    per_anchor = F.smooth_l1_loss(pred, target, beta=beta, reduction="none").sum(dim=1)
    return (per_anchor * weights.to(per_anchor.dtype)).sum()


def detection_loss(logits: torch.Tensor, residuals: torch.Tensor, labels: torch.Tensor, deltas: torch.Tensor,
                   cls_weight: float = 1.0, reg_weight: float = 2.0,
                   total: Callable[[torch.Tensor], torch.Tensor] | None = None,
                   anchor_weights: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Loss of a batch: ``logits`` (B, A), ``residuals`` (B, A, 7), target ``labels`` (B, A) in {-1, 0, 1}
    and ``deltas`` (B, A, 7). Returns {"loss", "cls", "reg"}, each divided by the number of positives, or by
    ``total`` of it where given (data-parallel training: the count over every process's batch).
    ``anchor_weights`` (B, A), if given, multiplies each anchor's focal and regression terms
    (:func:`perception.models.head.assign_weighted_targets`: objects only partners see count more); the
    normaliser stays the unweighted count of positives."""
    positives = labels == 1
    count = positives.sum()
    normaliser = (count if total is None else total(count)).clamp_min(1).to(logits.dtype)
    if anchor_weights is not None and anchor_weights.shape != labels.shape:
        raise ValueError(f"anchor_weights has shape {tuple(anchor_weights.shape)}, labels {tuple(labels.shape)}")
    weighted = anchor_weights is not None
    cls = focal_loss(logits.reshape(-1), labels.reshape(-1),
                     weights=anchor_weights.reshape(-1) if weighted else None) / normaliser
    reg = box_regression_loss(residuals[positives], deltas[positives],
                              weights=anchor_weights[positives] if weighted else None) / normaliser
    return {"loss": cls_weight * cls + reg_weight * reg, "cls": cls, "reg": reg}
