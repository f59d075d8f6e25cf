"""A detector from what a user names: a checkpoint path or a shipped detector's name
(:func:`perception.pretrained_names`). The environment's backends and the evaluation command both resolve
through :func:`resolve_detector`."""

from __future__ import annotations

import os
from pathlib import Path

from perception.detector import CooperativeDetector
from perception.pretrained import pretrained_names

__all__ = ["CHECKPOINT_SUFFIXES", "DetectorNotFoundError", "resolve_detector"]

# A name with one of these suffixes is a path, never a shipped detector's name.
CHECKPOINT_SUFFIXES = (".pt", ".pth")


class DetectorNotFoundError(FileNotFoundError, ValueError):
    """Neither a checkpoint file nor a shipped detector: a missing file and a bad name at once, so that callers
    catching either keep working."""


def resolve_detector(name_or_path: str | os.PathLike, device: str | None = None) -> CooperativeDetector:
    """The detector ``name_or_path`` names, on ``device``: a checkpoint file, or a shipped detector by name (its
    checksum verified, in eval mode). Anything with a checkpoint suffix (``.pt``, ``.pth``) or that exists on
    disk is taken as a path; :class:`DetectorNotFoundError` if it is not a file, or if a name is not shipped."""
    path = Path(name_or_path)
    if path.is_file():
        return CooperativeDetector.load(path, device=device)
    names = pretrained_names()
    if path.suffix in CHECKPOINT_SUFFIXES or path.exists() or str(name_or_path) not in names:
        raise DetectorNotFoundError(f"{name_or_path} is neither a checkpoint file nor a shipped detector "
                                    f"({', '.join(names)})")
    return CooperativeDetector.from_pretrained(str(name_or_path), device=device)
