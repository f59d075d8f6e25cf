"""Latency: which earlier frame's data a late message carries, the one rule the environment's channel, training
(``perception.training.train --delay-ms``) and evaluation (``perception.evaluation.evaluate --delay-ms``) share."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["delayed_frame", "delay_pair"]


def delayed_frame(timestamps: Callable[[int], float], first: int, index: int, delay_s: float,
                  present: Callable[[int], bool]) -> int:
    """The frame whose data a message ``delay_s`` seconds late carries when it arrives at frame ``index``: the
    latest frame from ``first`` (its episode's start) on, captured at least ``delay_s`` before ``index``, in
    which the sender is ``present``; the oldest such frame when none is that old (an episode's start, or the
    oldest frame still held)."""
    deadline = timestamps(index) - delay_s + 1e-9
    chosen = index
    for j in range(index, first - 1, -1):
        if present(j):
            chosen = j
            if timestamps(j) <= deadline:
                break
    return chosen


def delay_pair(delay_ms: Sequence[float]) -> tuple[float, float]:
    """``delay_ms`` checked: (low, high) milliseconds, 0 <= low <= high."""
    try:
        low, high = (float(v) for v in delay_ms)
    except (TypeError, ValueError):
        raise ValueError(f"delay_ms must be two numbers (low, high milliseconds), got {delay_ms!r}") from None
    if not (np.isfinite(low) and np.isfinite(high) and 0 <= low <= high):
        raise ValueError(f"delay_ms must be two numbers with 0 <= low <= high (milliseconds), got {delay_ms}")
    return low, high
