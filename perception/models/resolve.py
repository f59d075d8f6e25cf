"""A detector from what a user names: a checkpoint path or a shipped detector's name
(:func:`perception.pretrained_names`). The environment's backends and the evaluation command both resolve
through :func:`resolve_detector`."""

from __future__ import annotations

import os
from pathlib import Path

from perception.models.detector import CooperativeDetector
from perception.models.pretrained import pretrained_names

__all__ = ["DetectorNotFoundError", "resolve_detector"]



class DetectorNotFoundError(FileNotFoundError, ValueError):
    """Neither a checkpoint file nor a shipped detector: a missing file and a bad name at once, so that callers
    catching either keep working."""


def resolve_detector(name_or_path: str | os.PathLike, device: str | None = None) -> CooperativeDetector:
    """The detector ``name_or_path`` names, on ``device``: a shipped detector by name (its checksum verified,
    in eval mode), or else a checkpoint file. A shipped name always means the shipped detector, whatever the
    working directory holds (a stranger's file called ``lite-sada`` is never loaded in its place);
    :class:`DetectorNotFoundError` if it is neither a shipped name nor a file."""
    names = pretrained_names()
    if isinstance(name_or_path, str) and name_or_path in names:
        return CooperativeDetector.from_pretrained(name_or_path, device=device)
    path = Path(name_or_path)
    if path.is_file():
        return CooperativeDetector.load(path, device=device)
    raise DetectorNotFoundError(f"{name_or_path} is neither a checkpoint file nor a shipped detector "
                                f"({', '.join(names)})")
