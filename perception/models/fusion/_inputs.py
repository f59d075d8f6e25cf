"""Argument checks shared by the fusion models: the (features, mask, priors) triple of the fusion interface."""

from __future__ import annotations

import torch

from perception.utils.validation import check_finite_tensor

__all__ = ["check_fusion_inputs"]


def check_fusion_inputs(features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None, channels: int,
                        max_cav: int) -> torch.Tensor:
    """Validate ``features`` (B, n, C, H, W), ``mask`` (B, n, H, W) bool and ``priors`` (B, n, 3) | None.

    Returns the priors, zeros when ``None`` (speed 0, no delay, a vehicle). Raises ``ValueError`` naming the
    argument on a wrong shape, dtype or value.
    """
    if not isinstance(features, torch.Tensor) or features.dim() != 5 or not features.is_floating_point():
        raise ValueError(f"features must be a float tensor (B, n, C, H, W), got {_describe(features)}")
    b, n, c, h, w = features.shape
    if c != channels:
        raise ValueError(f"features must have {channels} channels, got {c}")
    if not 1 <= n <= max_cav:
        raise ValueError(f"features must hold 1 to max_cav={max_cav} vehicles, got {n}")
    if min(b, h, w) < 1:
        raise ValueError(f"features must not be empty, got shape {tuple(features.shape)}")
    check_finite_tensor(features, "features")
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool or tuple(mask.shape) != (b, n, h, w):
        raise ValueError(f"mask must be a bool tensor of shape {(b, n, h, w)}, got {_describe(mask)}")
    if priors is None:
        return features.new_zeros(b, n, 3)
    if not isinstance(priors, torch.Tensor) or tuple(priors.shape) != (b, n, 3):
        raise ValueError(f"priors must be a tensor of shape {(b, n, 3)}, got {_describe(priors)}")
    check_finite_tensor(priors, "priors")
    if bool((priors[..., 1] < 0).any()):
        raise ValueError("priors: the time delay (column 1) must be >= 0 seconds")
    if not bool(((priors[..., 2] == 0) | (priors[..., 2] == 1)).all()):
        raise ValueError("priors: the infrastructure flag (column 2) must be 0 or 1")
    return priors.to(features.dtype)


def _describe(value) -> str:
    """A tensor's dtype and shape, or the type of anything else, for error messages."""
    if isinstance(value, torch.Tensor):
        return f"{value.dtype} of shape {tuple(value.shape)}"
    return type(value).__name__
