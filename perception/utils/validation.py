"""The public argument-check module: the checks every package's public functions share (shapes, finiteness,
numbers, integers, flags), each raising ``ValueError`` that names the argument.

Loads no torch of its own (a config can be checked without it): a tensor is recognised once torch is loaded.
"""

from __future__ import annotations

import math
import sys

import numpy as np


def as_float_array(value, name: str, trailing: tuple[int | None, ...], dtype=np.float64) -> np.ndarray:
    """Return ``value`` as a finite numpy array of shape ``(..., *trailing)``; ``None`` matches any size.

    Raises ``ValueError`` naming ``name`` when the shape does not fit or a value is NaN or infinite.
    """
    if _is_tensor(value):
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric array, got {type(value).__name__}") from error
    check_shape(array.shape, name, trailing)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return array


def _is_tensor(value) -> bool:
    """Whether ``value`` is a torch tensor (there is none unless torch is loaded)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(value, torch.Tensor)


def check_shape(shape: tuple[int, ...], name: str, trailing: tuple[int | None, ...]) -> None:
    """Raise ``ValueError`` unless ``shape`` ends with ``trailing`` (``None`` matches any size)."""
    wanted = "(..., " + ", ".join("*" if t is None else str(t) for t in trailing) + ")"
    if len(shape) < len(trailing):
        raise ValueError(f"{name} must have shape {wanted}, got {tuple(shape)}")
    for got, want in zip(shape[len(shape) - len(trailing):], trailing, strict=True):
        if want is not None and got != want:
            raise ValueError(f"{name} must have shape {wanted}, got {tuple(shape)}")


def check_finite_tensor(tensor, name: str) -> None:
    """Raise ``ValueError`` if the torch ``tensor`` holds NaN or infinite values."""
    if tensor.numel() and not bool(tensor.isfinite().all()):
        raise ValueError(f"{name} contains NaN or infinite values")


def real_number(value, name: str, low: float = -math.inf, high: float = math.inf) -> float:
    """``value`` as a float, after checking that it is a finite real number (not a bool, not a string) from
    ``low`` to ``high``."""
    real = not isinstance(value, bool) and isinstance(value, int | float | np.integer | np.floating)
    if not real or not _finite(value) or not low <= value <= high:
        raise ValueError(f"{name} must be a finite number{_bounds(low, high)}, got {value!r}")
    return float(value)


def _finite(value) -> bool:
    """Whether a real number is finite; a Python int of any size too (numpy's test refuses those past int64)."""
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def _bounds(low: float, high: float) -> str:
    """The finite ones of ``low`` and ``high`` in words, for an error message."""
    if math.isfinite(low) and math.isfinite(high):
        return f" from {low:g} to {high:g}"
    if math.isfinite(low):
        return f" >= {low:g}"
    return f" <= {high:g}" if math.isfinite(high) else ""


def non_negative_number(value, name: str) -> float:
    """``value`` as a float, after checking that it is a finite real number >= 0 (not a bool, not a string)."""
    return real_number(value, name, low=0.0)


def positive_number(value, name: str) -> float:
    """``value`` as a float, after checking that it is a finite real number > 0 (not a bool, not a string)."""
    if real_number(value, name) <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def real_numbers(value, name: str, length: int | None = None) -> tuple[float, ...]:
    """``value``, a list or tuple of ``length`` finite real numbers (None: one or more), as a tuple of floats."""
    if not isinstance(value, list | tuple) or (len(value) != length if length is not None else not value):
        raise ValueError(f"{name} must be a list of {length or 'one or more'} numbers, got {value!r}")
    return tuple(real_number(v, f"{name}[{k}]") for k, v in enumerate(value))


def integer(value, name: str, minimum: int | None = 0) -> int:
    """``value`` as an int, after checking that it is an integer (not a bool, a float or a string) >= ``minimum``
    (None: of any sign)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or (minimum is not None and value < minimum):
        raise ValueError(f"{name} must be an integer{'' if minimum is None else f' >= {minimum}'}, got {value!r}")
    return int(value)


def flag(value, name: str) -> bool:
    """``value`` as a bool, after checking that it is one: ``"False"`` is a string that Python would read as true."""
    if not isinstance(value, bool | np.bool_):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)
