"""Detector checkpoint files: what they hold, reading them without unpickling arbitrary objects, writing them
atomically, and saying how a checkpoint differs from the detector it is loaded into.

A checkpoint is a ``torch.save``-d dict: ``format`` (:data:`CHECKPOINT_FORMAT`), ``config`` (the preset, as
:meth:`DetectorConfig.to_dict` gives it), ``fusion`` (the fusion name), ``fusion_options``, ``state_dict``
and ``extra`` (whatever the writer adds: epoch, validation scores ...). This module knows nothing of the
detector itself; :class:`perception.models.detector.CooperativeDetector` saves and loads through it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import torch
from torch import nn

from perception.models.config import DetectorConfig
from perception.utils.io import atomic_write

__all__ = ["CHECKPOINT_FORMAT", "checkpoint_header", "read_checkpoint", "write_checkpoint", "checkpoint_config",
           "check_compatible", "load_state", "config_differences", "load_plain"]

CHECKPOINT_FORMAT = "coopenv-detector/1"


def checkpoint_header(config: DetectorConfig, fusion: str, fusion_options: dict) -> dict:
    """What a checkpoint records of a detector besides its weights."""
    return {"format": CHECKPOINT_FORMAT, "config": config.to_dict(), "fusion": fusion,
            "fusion_options": dict(fusion_options)}


def write_checkpoint(path: str | os.PathLike, payload: dict) -> Path:
    """``torch.save`` ``payload`` to ``path`` atomically (temp file, then rename)."""
    return atomic_write(path, lambda handle: torch.save(payload, handle))


def load_plain(path: str | os.PathLike, what: str, map_location="cpu"):
    """``torch.load(weights_only=True)`` of a file that should be a ``what`` (plain tensors and containers, never
    unpickled objects). ``FileNotFoundError`` if it is missing; otherwise ``ValueError`` naming the file and
    torch's reason, without torch's advice to retry with ``weights_only=False`` (that would run whatever code
    the file holds)."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as error:  # torch raises many kinds for a corrupt or foreign file
        raise ValueError(f"{path}: not a valid {what} for this project ({_load_failure(error)})") from None


def _load_failure(error: Exception) -> str:
    """Why torch refused a file, without its hints to load it unsafely or to allowlist its classes."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(error))
    if "Weights only load failed" in text:
        reason = text.split("WeightsUnpickler error:", 1)[1] if "WeightsUnpickler error:" in text else ""
        reason = re.split(r"Please use `torch\.serialization|Check the documentation of torch\.load", reason)[0]
        reason = " ".join(reason.replace(" by default", "").split()).rstrip(".")
        text = "it holds something other than plain tensors and containers" + (f": {reason}" if reason else "")
    if "weights_only" in text or "will likely succeed" in text:  # any other wording of the same advice
        text = "refused by the weights-only loader"
    return f"{type(error).__name__}: {' '.join(text.split())}" if text.strip() else type(error).__name__


def read_checkpoint(path: str | os.PathLike) -> dict:
    """A checkpoint's contents, read without unpickling arbitrary objects, its parts' types checked;
    ``ValueError`` naming the file if it is not a detector checkpoint, ``FileNotFoundError`` if it is missing."""
    checkpoint = load_plain(path, "detector checkpoint")
    version = checkpoint.get("format") if isinstance(checkpoint, dict) else None
    if not isinstance(version, str) or version != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a valid detector checkpoint for this project (format {CHECKPOINT_FORMAT!r} "
                         "expected)")
    for key in ("config", "fusion", "state_dict"):
        if key not in checkpoint:
            raise ValueError(f"{path}: not a valid detector checkpoint for this project: it lacks {key!r}")
    for key, kind, required in (("config", dict, True), ("fusion", str, True), ("fusion_options", dict, False),
                                ("state_dict", dict, True), ("extra", dict, False)):
        if (required or key in checkpoint) and not isinstance(checkpoint[key], kind):
            raise ValueError(f"{path}: not a valid detector checkpoint for this project: {key!r} must be a "
                             f"{kind.__name__}, got {type(checkpoint[key]).__name__}")
    for key in ("config", "fusion_options", "state_dict"):
        if not all(isinstance(name, str) for name in checkpoint.get(key, {})):
            raise ValueError(f"{path}: not a valid detector checkpoint for this project: {key!r} has keys that are "
                             "not strings")
    if not all(isinstance(value, torch.Tensor) for value in checkpoint["state_dict"].values()):
        raise ValueError(f"{path}: not a valid detector checkpoint for this project: 'state_dict' holds values "
                         "that are not tensors")
    return checkpoint


def checkpoint_config(checkpoint: dict, path: str | os.PathLike) -> DetectorConfig:
    """The preset a checkpoint was saved with; ``ValueError`` naming the file if it is not a valid one."""
    try:
        return DetectorConfig.from_dict(checkpoint["config"])
    except (ValueError, TypeError, KeyError, AttributeError) as error:  # a config's values of the wrong type
        raise ValueError(f"{path}: not a valid detector checkpoint for this project: its config is bad "
                         f"({type(error).__name__}: {error})") from error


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
    except (RuntimeError, TypeError, ValueError) as error:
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
