"""Argument checks shared by the public functions: shapes and finiteness, with errors naming the argument."""

from __future__ import annotations

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor


def as_float_array(value, name: str, trailing: tuple[int | None, ...], dtype=np.float64) -> np.ndarray:
    """Return ``value`` as a finite numpy array of shape ``(..., *trailing)``; ``None`` matches any size.

    Raises ``ValueError`` naming ``name`` when the shape does not fit or a value is NaN or infinite.
    """
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric array, got {type(value).__name__}") from error
    check_shape(array.shape, name, trailing)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return array


def check_shape(shape: tuple[int, ...], name: str, trailing: tuple[int | None, ...]) -> None:
    """Raise ``ValueError`` unless ``shape`` ends with ``trailing`` (``None`` matches any size)."""
    wanted = "(..., " + ", ".join("*" if t is None else str(t) for t in trailing) + ")"
    if len(shape) < len(trailing):
        raise ValueError(f"{name} must have shape {wanted}, got {tuple(shape)}")
    for got, want in zip(shape[len(shape) - len(trailing):], trailing, strict=True):
        if want is not None and got != want:
            raise ValueError(f"{name} must have shape {wanted}, got {tuple(shape)}")


def check_finite_tensor(tensor: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``tensor`` holds NaN or infinite values."""
    if tensor.numel() and not bool(torch.isfinite(tensor).all()):
        raise ValueError(f"{name} contains NaN or infinite values")


def non_negative_number(value, name: str) -> float:
    """``value`` as a float, after checking that it is a finite real number >= 0 (not a bool, not a string)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating) \
            or not np.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)
