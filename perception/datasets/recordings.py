"""Recordings on disk, recognised and opened in one place: OPV2V folders, CODD files or folders of them,
``coopenv export`` folders (OPV2V frames with a ``manifest.json`` of their episodes) and folders of exports
(a coop-synth split).

:func:`open_recording` tells which a path holds and opens it; :func:`read_manifest` reads and checks an
export's manifest. Manifests come from strangers like the rest of a dataset: a manifest must be a regular
file inside the export (a link may not lead out, a FIFO is refused before it is opened), at most
:data:`MAX_MANIFEST_BYTES`, and the episode names it holds are plain folder names inside the export. Only the
episodes an export marks complete are served, and each of them must have its frames on disk.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from pathlib import Path

from perception.datasets.codd import CODD, SUFFIXES
from perception.datasets.common import DatasetError, EpisodeSequence, inside_root, regular_file
from perception.datasets.opv2v import OPV2V
from perception.datasets.scene import Frame
from perception.utils.validation import flag, integer

__all__ = ["MANIFEST", "MAX_MANIFEST_BYTES", "EPISODE_NAME", "FrameSubset", "read_manifest", "complete_episodes",
           "open_recording"]

MANIFEST = "manifest.json"
MAX_MANIFEST_BYTES = 4 << 20  # a manifest lists episodes, ~100 bytes each: 4 MiB is tens of thousands of them
EPISODE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")  # a plain folder name: no separator, no leading dot


class FrameSubset(EpisodeSequence):
    """Some episodes of one or more readers as one sequence, optionally a window ``frames = (start, stop)``
    of each episode (CODD's convention: the first 100 frames of a snippet train, the last 25 test)."""

    kind = "frames"

    def __init__(self, parts: Sequence[tuple[EpisodeSequence, Sequence[str], str]],
                 frames: tuple[int | None, int | None] | None = None):
        self._parts: dict[str, tuple[EpisodeSequence, str, range]] = {}
        for reader, episodes, prefix in parts:
            for episode in episodes:
                length = reader.episode_length(episode)
                window = range(length)[slice(*frames)] if frames is not None else range(length)
                if len(window):
                    self._parts[f"{prefix}{episode}"] = (reader, episode, window)
        if not self._parts:
            raise DatasetError("no frames selected (check the data path and the frame window)")

    @property
    def episodes(self) -> list[str]:
        return list(self._parts)

    def episode_length(self, episode: str) -> int:
        return len(self._parts[episode][2])

    def frame(self, episode: str, index: int) -> Frame:
        reader, name, window = self._parts[episode]
        return reader.frame(name, window[index])


def _manifest_text(root: Path) -> str:
    """The text of ``root``'s manifest, after checking that it is a regular file inside ``root`` (a link may
    point elsewhere in the export, never out) of at most :data:`MAX_MANIFEST_BYTES`."""
    path = root / MANIFEST
    if not os.path.lexists(path):
        raise DatasetError(f"missing export manifest {path}")
    resolved = regular_file(path, root)  # checked before opening: a FIFO would block the open
    try:
        info = resolved.stat()
        if info.st_size > MAX_MANIFEST_BYTES:
            raise DatasetError(f"{path}: manifest of {info.st_size} bytes, over the limit of {MAX_MANIFEST_BYTES}")
        with open(resolved, "rb") as handle:
            data = handle.read(MAX_MANIFEST_BYTES + 1)
    except OSError as error:
        raise DatasetError(f"{path}: unreadable manifest ({error})") from error
    if len(data) > MAX_MANIFEST_BYTES:  # it grew after the check
        raise DatasetError(f"{path}: manifest over the limit of {MAX_MANIFEST_BYTES} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise DatasetError(f"{path}: unreadable manifest ({error})") from error


def read_manifest(root: str | os.PathLike) -> dict:
    """The manifest of the export under ``root``, checked: a JSON object with a list ``episodes`` of objects,
    each with a distinct ``name`` (a plain folder name inside ``root``), a boolean ``complete``, an integer
    ``seed`` >= 0 and, if present, an integer ``frames`` >= 0. ``DatasetError`` naming the file otherwise."""
    root = Path(root)
    path = root / MANIFEST
    text = _manifest_text(root)
    try:
        manifest = json.loads(text)
    except (ValueError, RecursionError) as error:  # JSONDecodeError, and integers too long to convert
        raise DatasetError(f"{path}: unreadable manifest ({error})") from error
    episodes = manifest.get("episodes") if isinstance(manifest, dict) else None
    if not isinstance(episodes, list) or not all(isinstance(e, dict) for e in episodes):
        raise DatasetError(f"{path}: a manifest must be a mapping with a list of episodes")
    names = set()
    for episode in episodes:
        name = episode.get("name")
        if not isinstance(name, str) or not EPISODE_NAME.fullmatch(name):
            raise DatasetError(f"{path}: episode name {name!r} is not a plain folder name")
        if name in names:
            raise DatasetError(f"{path}: episode {name!r} is listed twice")
        names.add(name)
        inside_root(root / name, root)
        try:
            flag(episode.get("complete"), f"episode {name!r}: 'complete'")
            integer(episode.get("seed"), f"episode {name!r}: 'seed'")
            if "frames" in episode:
                integer(episode["frames"], f"episode {name!r}: 'frames'")
        except ValueError as error:
            raise DatasetError(f"{path}: {error}") from None
    return manifest


def complete_episodes(root: str | os.PathLike, reader: OPV2V) -> list[str]:
    """The episodes the manifest under ``root`` marks complete, in its order; ``DatasetError`` if one of them
    has no frames in ``reader`` (the export's frames)."""
    names = [episode["name"] for episode in read_manifest(root)["episodes"] if episode["complete"]]
    missing = sorted(set(names) - set(reader.episodes))
    if missing:
        raise DatasetError(f"{Path(root) / MANIFEST}: complete episodes without frames on disk: {missing}")
    return names


def open_recording(path: str | os.PathLike) -> tuple[str, EpisodeSequence, list[str]]:
    """Recognise and open the recording at ``path``: ``(kind, reader, episodes)``, where ``kind`` is
    ``"codd"`` (an HDF5 file, or a folder holding some: its snippets), ``"export"`` (a folder with a
    ``coopenv export`` manifest: its complete episodes), ``"exports"`` (a folder of exports: their complete
    episodes, named ``<export>/<episode>``) or ``"opv2v"`` (any other folder: its scenarios)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no recording at {path}")
    if not path.is_dir():
        regular_file(path)  # a FIFO (or a device) is refused before anything opens it
    if path.is_file() or any(p.suffix in SUFFIXES for p in path.iterdir()):
        reader = CODD(path)
        return "codd", reader, reader.episodes
    if os.path.lexists(path / MANIFEST):
        reader = OPV2V(path)
        names = complete_episodes(path, reader)
        if not names:
            raise DatasetError(f"{path / MANIFEST}: the export has no complete episode yet")
        return "export", reader, names
    exports = sorted(p for p in path.iterdir() if p.is_dir() and os.path.lexists(p / MANIFEST))
    if exports:
        parts = []
        for folder in exports:
            reader = OPV2V(inside_root(folder, path))  # a linked export may not lead out of the folder either
            parts.append((reader, complete_episodes(folder, reader), f"{folder.name}/"))
        if not any(names for _, names, _ in parts):
            raise DatasetError(f"{path}: none of its exports has a complete episode yet")
        reader = FrameSubset(parts)
        return "exports", reader, reader.episodes
    reader = OPV2V(path)
    return "opv2v", reader, reader.episodes
