"""Detector checkpoint files: what they hold, reading them without unpickling arbitrary objects, writing them
atomically, and saying how a checkpoint differs from the detector it is loaded into.

A checkpoint is a ``torch.save``-d dict: ``format`` (:data:`CHECKPOINT_FORMAT`), ``config`` (the preset, as
:meth:`DetectorConfig.to_dict` gives it), ``fusion`` (the fusion name), ``fusion_options``, ``state_dict``
and ``extra`` (whatever the writer adds: epoch, validation scores ...). This module knows nothing of the
detector itself; :class:`perception.detector.CooperativeDetector` saves and loads through it.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from perception.config import DetectorConfig
from perception.io import atomic_write

__all__ = ["CHECKPOINT_FORMAT", "checkpoint_header", "read_checkpoint", "write_checkpoint", "checkpoint_config",
           "check_compatible", "load_state", "config_differences"]

CHECKPOINT_FORMAT = "coopenv-detector/1"


def checkpoint_header(config: DetectorConfig, fusion: str, fusion_options: dict) -> dict:
    """What a checkpoint records of a detector besides its weights."""
    return {"format": CHECKPOINT_FORMAT, "config": config.to_dict(), "fusion": fusion,
            "fusion_options": dict(fusion_options)}


def write_checkpoint(path: str | os.PathLike, payload: dict) -> Path:
    """``torch.save`` ``payload`` to ``path`` atomically (temp file, then rename)."""
    return atomic_write(path, lambda handle: torch.save(payload, handle))


def read_checkpoint(path: str | os.PathLike) -> dict:
    """A checkpoint's contents, read without unpickling arbitrary objects; ``ValueError`` naming the file if it
    is not a detector checkpoint, ``FileNotFoundError`` if it is missing."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as error:  # torch raises many kinds for a corrupt or foreign file
        raise ValueError(f"{path}: not a readable detector checkpoint ({error})") from error
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a coopenv detector checkpoint (format {CHECKPOINT_FORMAT!r} expected)")
    for key in ("config", "fusion", "state_dict"):
        if key not in checkpoint:
            raise ValueError(f"{path}: checkpoint lacks {key!r}")
    return checkpoint


def checkpoint_config(checkpoint: dict, path: str | os.PathLike) -> DetectorConfig:
    """The preset a checkpoint was saved with; ``ValueError`` naming the file if it is not a valid one."""
    try:
        return DetectorConfig.from_dict(checkpoint["config"])
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from error


def check_compatible(checkpoint: dict, config: DetectorConfig, fusion: str, fusion_options: dict,
                          path: str | os.PathLike) -> None:
    """Raise ``ValueError``, naming every differing part, unless ``checkpoint`` was saved for this preset,
    fusion name and fusion options."""
    mismatches = config_differences(checkpoint["config"], config.to_dict())
    if checkpoint["fusion"] != fusion:
        mismatches.insert(0, f"fusion {checkpoint['fusion']!r} vs {fusion!r}")
    if checkpoint.get("fusion_options", {}) != fusion_options:
        mismatches.append(f"fusion options {checkpoint.get('fusion_options')} vs {fusion_options}")
    if mismatches:
        raise ValueError(f"{path} was saved for preset {checkpoint['config'].get('name')!r}, fusion "
                         f"{checkpoint['fusion']!r}; this detector differs in: " + "; ".join(mismatches))


def load_state(module: nn.Module, checkpoint: dict, path: str | os.PathLike) -> None:
    """Load a checkpoint's weights into ``module``; ``ValueError`` naming the file if they do not fit."""
    try:
        module.load_state_dict(checkpoint["state_dict"])
    except RuntimeError as error:
        raise ValueError(f"{path}: weights do not fit this detector: {error}") from error


def config_differences(saved, current, prefix: str = "") -> list[str]:
    """Human-readable differences between two nested config mappings (the preset name aside)."""
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for key in sorted(set(saved) | set(current)):
            if key == "name":
                continue
            out += config_differences(saved.get(key), current.get(key), f"{prefix}{key}.")
        return out
    if isinstance(saved, (list, tuple)) and isinstance(current, (list, tuple)) and len(saved) == len(current):
        if all(isinstance(a, dict) for a in saved):
            return [d for k, (a, b) in enumerate(zip(saved, current, strict=True))
                    for d in config_differences(a, b, f"{prefix}{k}.")]
        saved, current = list(saved), list(current)
    return [] if saved == current else [f"{prefix.rstrip('.')} {saved} vs {current}"]
