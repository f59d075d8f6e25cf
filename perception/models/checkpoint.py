"""Detector checkpoint files: what they hold, reading them without unpickling arbitrary objects, writing them
atomically, and saying how a checkpoint differs from the detector it is loaded into.

A checkpoint is a ``torch.save``-d dict: ``format`` (:data:`CHECKPOINT_FORMAT`), ``config`` (the preset, as
:meth:`DetectorConfig.to_dict` gives it), ``fusion`` (the fusion name), ``fusion_options``, ``state_dict``
and ``extra`` (whatever the writer adds: epoch, validation scores ...). This module knows nothing of the
detector itself; :class:`perception.models.detector.CooperativeDetector` saves and loads through it.
"""

from __future__ import annotations

import io
import os
import pickletools
import re
import stat
import zipfile
from pathlib import Path

import torch
from torch import nn

from perception.models.config import DetectorConfig
from perception.utils.io import atomic_write

__all__ = ["CHECKPOINT_FORMAT", "checkpoint_header", "read_checkpoint", "write_checkpoint", "checkpoint_config",
           "check_compatible", "load_state", "config_differences", "load_plain", "MAX_DETECTOR_BYTES"]

CHECKPOINT_FORMAT = "coopenv-detector/1"
# The most a detector checkpoint may hold, on disk and inflated: the shipped ones are under 2 MB (float16, lite),
# a paper-opv2v checkpoint in float32 some 40 MB; the config's MAX_BACKBONE_WEIGHTS alone is 256 MB.
MAX_DETECTOR_BYTES = 512 << 20


def checkpoint_header(config: DetectorConfig, fusion: str, fusion_options: dict) -> dict:
    """What a checkpoint records of a detector besides its weights."""
    return {"format": CHECKPOINT_FORMAT, "config": config.to_dict(), "fusion": fusion,
            "fusion_options": dict(fusion_options)}


def write_checkpoint(path: str | os.PathLike, payload: dict) -> Path:
    """``torch.save`` ``payload`` to ``path`` atomically (temp file, then rename)."""
    return atomic_write(path, lambda handle: torch.save(payload, handle))


def load_plain(path: str | os.PathLike, what: str, map_location="cpu", max_bytes: int | None = None):
    """``torch.load(weights_only=True)`` of a file that should be a ``what`` (plain tensors and containers, never
    unpickled objects), after checking that it is a regular file of at most ``max_bytes`` (default
    :data:`MAX_DETECTOR_BYTES`) whose zip entries are stored uncompressed and add up to at most that: torch.save
    never compresses, so a compressed entry is a crafted file that would be inflated in memory. ``FileNotFoundError``
    if it is missing; otherwise ``ValueError`` naming the file and the reason (torch's without its advice to retry
    with ``weights_only=False``, which would run whatever code the file holds)."""
    limit = MAX_DETECTOR_BYTES if max_bytes is None else max_bytes
    # O_NONBLOCK: opening a FIFO returns at once (instead of waiting for a writer), and fstat then refuses it.
    with os.fdopen(os.open(path, os.O_RDONLY | os.O_NONBLOCK), "rb") as handle:
        problem = _unsafe_file(handle, limit)
        if problem is not None:
            raise ValueError(f"{path}: not a valid {what} for this project: {problem}")
        handle.seek(0)
        try:
            return torch.load(handle, map_location=map_location, weights_only=True)
        except Exception as error:  # torch raises many kinds for a corrupt or foreign file
            raise ValueError(f"{path}: not a valid {what} for this project ({_load_failure(error)})") from None


def _unsafe_file(handle: io.BufferedReader, limit: int) -> str | None:
    """Why the open file ``handle`` must not reach ``torch.load`` (not a regular file, over ``limit`` bytes on disk
    or inflated, compressed entries, torch's legacy format whose storages are sized by the file's word), or None."""
    info = os.fstat(handle.fileno())
    if not stat.S_ISREG(info.st_mode):
        return "not a regular file"
    if info.st_size > limit:
        return f"a file of {info.st_size} bytes, more than the {limit} bytes allowed"
    try:
        with zipfile.ZipFile(handle) as archive:
            entries = archive.infolist()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError):
        handle.seek(0)
        return "torch's legacy (pre-zip) format, which this project does not read" if _legacy(handle) else None
    compressed = [e.filename for e in entries if e.compress_type != zipfile.ZIP_STORED]
    if compressed:
        return f"its entry {compressed[0]!r} is compressed (torch.save stores entries as they are)"
    inflated = sum(e.file_size for e in entries)
    if inflated > limit:
        return f"its entries hold {inflated} bytes, more than the {limit} bytes allowed"
    return None


def _legacy(handle: io.BufferedReader) -> bool:
    """Whether the file opens with a pickled number (torch's legacy magic number), read as opcodes, never unpickled:
    that format sizes its storages by what the file says before reading them. Other non-zip files go to
    ``torch.load``, whose weights-only unpickler names what they hold."""
    try:
        names = [op.name for op, _, _ in pickletools.genops(handle)]
    except Exception:  # not a pickle at all: torch.load names it
        return False
    return [n for n in names if n not in ("PROTO", "FRAME")] in (["LONG1", "STOP"], ["LONG4", "STOP"],
                                                                   ["LONG", "STOP"], ["INT", "STOP"])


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
    for name, tensor in checkpoint["state_dict"].items():
        if tensor.is_floating_point() and tensor.numel() and not bool(tensor.isfinite().all()):
            raise ValueError(f"{path}: not a valid detector checkpoint for this project: weight {name!r} holds NaN or "
                             "infinite values (a diverged run?)")
    checkpoint_config(checkpoint, path)  # every size bounded here, so that no caller builds a detector that is not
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
