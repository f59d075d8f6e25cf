"""What the dataset readers share: the errors a bad file raises, the episode-indexed frame sequence, the
check that keeps every path inside the dataset root, the check that a file is a regular one before any reader
opens it (a FIFO would block the open forever), finite-point filtering and a vectorised count of points
inside boxes."""

from __future__ import annotations

import bisect
import functools
import os
import stat
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from perception.utils.validation import as_float_array

__all__ = [
    "DatasetError",
    "DatasetWarning",
    "EpisodeSequence",
    "inside_root",
    "regular_file",
    "finite_points",
    "count_points_in_boxes",
]

# Candidate (point, box) pairs handled at once by count_points_in_boxes: bounds its memory to ~100 MB.
_CHUNK_PAIRS = 1 << 22


class DatasetError(ValueError):
    """A dataset file is missing, truncated, corrupt or inconsistent; the message names the file."""


class DatasetWarning(UserWarning):
    """Something in a dataset was skipped or dropped (the message says what and where)."""


class EpisodeSequence(Sequence):
    """Frames of recorded episodes (scenarios, snippets) as one sequence, episode after episode. Subclasses
    give :attr:`episodes`, :meth:`episode_length` and :meth:`frame`; indexing and iteration come from them."""

    kind = "recording"

    @property
    def episodes(self) -> list[str]:
        raise NotImplementedError

    def episode_length(self, episode: str) -> int:
        raise NotImplementedError

    def frame(self, episode: str, index: int):
        raise NotImplementedError

    @functools.cached_property
    def _starts(self) -> list[int]:
        return np.cumsum([0] + [self.episode_length(e) for e in self.episodes]).tolist()

    def __len__(self) -> int:
        return self._starts[-1]

    def __getitem__(self, index: int):
        if not isinstance(index, int | np.integer):
            raise TypeError(f"{self.kind} indices must be integers, got {type(index).__name__}")
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range for {len(self)} frames")
        position = bisect.bisect_right(self._starts, index) - 1
        return self.frame(self.episodes[position], int(index - self._starts[position]))

    def episode_start(self, index: int) -> int:
        """The index of the first frame of the episode that frame ``index`` belongs to."""
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range for {len(self)} frames")
        return self._starts[bisect.bisect_right(self._starts, index) - 1]

    def __iter__(self) -> Iterator:
        for episode in self.episodes:
            for index in range(self.episode_length(episode)):
                yield self.frame(episode, index)


def inside_root(path: str | os.PathLike, root: str | os.PathLike) -> Path:
    """``path`` resolved (symbolic links followed), after checking that it stays inside ``root``.

    Datasets come from strangers: a link or a name read from a file must never lead outside the dataset.
    """
    resolved, resolved_root = Path(path).resolve(), Path(root).resolve()
    if resolved != resolved_root and resolved_root not in resolved.parents:
        raise DatasetError(f"{path} points outside the dataset root {root} (to {resolved})")
    return resolved


def regular_file(path: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """``path`` (resolved inside ``root`` when given, see :func:`inside_root`), after ``os.stat`` says it is a
    regular file: every reader calls this before opening a dataset file, since opening a FIFO blocks until
    someone writes to it and a device may never end. ``DatasetError`` naming ``path`` otherwise."""
    resolved = inside_root(path, root) if root is not None else Path(path)
    try:
        mode = os.stat(resolved).st_mode
    except FileNotFoundError:
        raise DatasetError(f"missing file {path}") from None
    except OSError as error:
        raise DatasetError(f"{path}: cannot be read ({error})") from error
    if not stat.S_ISREG(mode):
        kind = ("a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else
                "a socket" if stat.S_ISSOCK(mode) else "a device")
        raise DatasetError(f"{path}: must be a regular file, not {kind}")
    return resolved


def finite_points(points: np.ndarray, source) -> np.ndarray:
    """``points`` without the rows holding NaN or infinite values; warns with their number and ``source``."""
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        warnings.warn(f"{source}: dropped {int((~finite).sum())} of {len(points)} points with NaN or infinite "
                      "values", DatasetWarning, stacklevel=3)
        points = points[finite]
    return points


def count_points_in_boxes(points, boxes) -> np.ndarray:
    """(M,) number of ``points`` (N, >=3) inside each of ``boxes`` (M, 7), both in the same frame.

    Boxes turn only about z. Points are bucketed by whole metres of x (a linear-time radix sort of int16
    keys); each box takes the run of points in the buckets its x-extent covers (``searchsorted``) and
    only those candidate pairs are tested, in bounded chunks.
    """
    keep_float32 = isinstance(points, np.ndarray) and points.dtype == np.float32  # no copy of a large cloud
    points = as_float_array(points, "points", (None,), dtype=np.float32 if keep_float32 else np.float64)
    boxes = as_float_array(boxes, "boxes", (7,))
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must have shape (N, >=3), got {points.shape}")
    if boxes.ndim != 2:
        raise ValueError(f"boxes must have shape (M, 7), got {boxes.shape}")
    counts = np.zeros(len(boxes), np.int64)
    if len(points) == 0 or len(boxes) == 0:
        return counts
    limits = np.iinfo(np.int16)
    keys = np.clip(np.floor(points[:, 0]), limits.min, limits.max).astype(np.int16)
    order = np.argsort(keys, kind="stable")  # radix sort for 16-bit keys
    sorted_keys = keys[order]
    cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    x_extent = 0.5 * (np.abs(cos) * boxes[:, 3] + np.abs(sin) * boxes[:, 4])
    first_key = np.clip(np.floor(boxes[:, 0] - x_extent), limits.min, limits.max)
    last_key = np.clip(np.floor(boxes[:, 0] + x_extent), limits.min, limits.max)
    start = np.searchsorted(sorted_keys, first_key.astype(np.int16), side="left")
    stop = np.searchsorted(sorted_keys, last_key.astype(np.int16), side="right")
    candidates = stop - start
    group_of_box = np.cumsum(candidates) // _CHUNK_PAIRS
    for group in np.unique(group_of_box):
        members = np.flatnonzero(group_of_box == group)
        runs = candidates[members]
        box = np.repeat(members, runs)
        offsets = np.arange(runs.sum()) - np.repeat(np.cumsum(runs) - runs, runs)
        delta = points[order[np.repeat(start[members], runs) + offsets], :3] - boxes[box, :3]
        along = cos[box] * delta[:, 0] + sin[box] * delta[:, 1]
        across = cos[box] * delta[:, 1] - sin[box] * delta[:, 0]
        inside = ((np.abs(along) <= boxes[box, 3] / 2) & (np.abs(across) <= boxes[box, 4] / 2)
                  & (np.abs(delta[:, 2]) <= boxes[box, 5] / 2))
        counts += np.bincount(box[inside], minlength=len(boxes))
    return counts


