"""CODD (the Cooperative Driving Dataset): one HDF5 file per snippet, every vehicle carrying a LiDAR.

Datasets of a snippet file (official release: 125 frames at 5 fps, 50k points per cloud):

- ``point_cloud`` (``pointcloud`` in the CODD README) float16 ``[frames, vehicles, points, 4]``: x, y, z,
  intensity in each sensor's frame, zero-padded to a common length (the padding is dropped here);
- ``lidar_pose`` float32 ``[frames, vehicles, 6]``: x, y, z, pitch, yaw, roll (degrees; note the angle
  order differs from OPV2V's);
- ``vehicle_boundingbox`` and ``pedestrian_boundingbox`` float32 ``[frames, n, 8]``: x, y, z of the box
  centre, yaw, pitch (degrees), length (along the heading), width, height.

All of it is Unreal Engine's left-handed frame and is converted here. Vehicle ``i`` is CAV ``str(i)`` and
object ``i`` (its own box is in the list); pedestrian ``j`` is object ``n_vehicles + j``; indices are stable
across frames. Rows left at zero (an actor that was never spawned) are absent. CODD stores no speeds: a
CAV's speed is its LiDAR's horizontal displacement to the previous frame (the next one for frame 0) over the
frame period. ``num_points`` counts each CAV's points inside each box.

Bad input: a missing, truncated or corrupt file, a missing dataset, inconsistent shapes or a dtype that is not
real numbers (compound, complex, strings) raise :class:`DatasetError` naming the file; a snippet that is not a
regular file (a FIFO would block the reader) is refused before it is opened; NaN or infinite points are
dropped with a :class:`DatasetWarning`; a NaN pose or box raises. A snippet must hold its own data: a dataset
with external storage, a virtual dataset or one reached through an external link (or a soft link through one)
is refused before anything is read, since it would read files outside the dataset root. Sizes are checked
before anything is allocated: at most :data:`MAX_FRAMES` frames, :data:`MAX_VEHICLES` vehicles,
:data:`MAX_PEDESTRIANS` pedestrians and :data:`MAX_FRAME_POINTS` points (all vehicles' padded clouds together)
in a frame, and HDF5 chunks of at most :data:`MAX_CHUNK_BYTES` bytes.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from h5py import h5d

from perception.datasets.common import (
    DatasetError,
    EpisodeSequence,
    count_points_in_boxes,
    finite_points,
    regular_file,
)
from perception.datasets.scene import CAV, PEDESTRIAN, VEHICLE, Frame, Objects
from perception.utils.geometry import (
    boxes_from_left_handed,
    invert_pose,
    points_from_left_handed,
    pose_from_carla,
    transform_boxes,
)

__all__ = ["CODD", "FPS", "MAX_FRAMES", "MAX_VEHICLES", "MAX_PEDESTRIANS", "MAX_FRAME_POINTS", "MAX_CHUNK_BYTES"]

FPS = 5.0
SUFFIXES = (".hdf5", ".h5")
# Bounds on what a snippet may declare, far above the official release (125 frames, a few dozen actors, 50k
# points per cloud): a tiny file can declare any shape, and a frame read allocates what the shape says.
MAX_FRAMES = 1 << 20
MAX_VEHICLES = 512
MAX_PEDESTRIANS = 4096
MAX_FRAME_POINTS = 1 << 23  # padded points of all vehicles' clouds in one frame (~64 MB as float16)
MAX_CHUNK_BYTES = 1 << 28  # HDF5 decompresses a whole chunk to read any part of it
_POINT_KEYS = ("point_cloud", "pointcloud")
_KEYS = ("lidar_pose", "vehicle_boundingbox", "pedestrian_boundingbox")
_OPEN_FILES = 8
_MAX_SOFT_LINKS = 16


@dataclass(frozen=True)
class _Snippet:
    path: Path
    points_key: str
    frames: int
    vehicles: int
    pedestrians: int


class CODD(EpisodeSequence):
    """CODD frames of one snippet file or of every ``*.hdf5`` / ``*.h5`` file in a folder, in file then time
    order. :attr:`episodes` lists the snippets (file stems); :meth:`frame` reads one frame of one snippet.
    ``fps`` is the snippet frame rate (5 in the official release)."""

    kind = "CODD"

    def __init__(self, path: str | os.PathLike, *, fps: float = FPS):
        path = Path(path)
        if path.is_dir():
            self.root = path
            files = sorted(p for p in path.iterdir() if p.suffix in SUFFIXES and not p.name.startswith("."))
        elif path.exists():
            regular_file(path)  # a FIFO is refused, not opened
            self.root, files = path.parent, [path]
        else:
            raise FileNotFoundError(f"CODD path {path} is neither a snippet file nor a folder")
        if not files:
            raise DatasetError(f"{path}: no CODD snippet (*.hdf5, *.h5) found")
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {fps}")
        self.fps = float(fps)
        self._handles: OrderedDict[str, h5py.File] = OrderedDict()
        self._snippets = {}
        for file in files:
            snippet = self._inspect(file)
            if snippet.frames:
                self._snippets[file.stem] = snippet
        if not self._snippets:
            raise DatasetError(f"{path}: the CODD snippets hold no frames")

    # -------------------------------------------------------------------------------------------- files

    def _open(self, path: Path) -> h5py.File:
        key = str(path)
        if key in self._handles:
            self._handles.move_to_end(key)
            return self._handles[key]
        try:
            handle = h5py.File(regular_file(path, self.root), "r")
        except OSError as error:
            raise DatasetError(f"{path}: not a readable HDF5 file ({error})") from error
        self._handles[key] = handle
        if len(self._handles) > _OPEN_FILES:
            self._handles.popitem(last=False)[1].close()
        return handle

    def _inspect(self, path: Path) -> _Snippet:
        """Check a snippet's datasets and shapes (without reading the data)."""
        try:
            return self._layout(path, self._open(path))
        except (KeyError, RuntimeError, OSError, ValueError) as error:
            if isinstance(error, DatasetError):
                raise
            raise DatasetError(f"{path}: corrupt HDF5 structure ({error})") from error

    @staticmethod
    def _layout(path: Path, handle: h5py.File) -> _Snippet:
        points_key = next((key for key in _POINT_KEYS if handle.get(key, getlink=True) is not None), None)
        missing = [key for key in _KEYS if handle.get(key, getlink=True) is None]
        if points_key is None or missing:
            missing = ([] if points_key else ["point_cloud"]) + missing
            raise DatasetError(f"{path}: not a CODD snippet, missing dataset(s) {', '.join(missing)}")
        datasets = _datasets(path, handle, points_key)
        shapes = {key: dataset.shape for key, dataset in datasets.items()}
        clouds, poses = shapes[points_key], shapes["lidar_pose"]
        vehicles, pedestrians = shapes["vehicle_boundingbox"], shapes["pedestrian_boundingbox"]
        if (len(clouds) != 4 or clouds[3] != 4 or poses != clouds[:2] + (6,) or vehicles != clouds[:2] + (8,)
                or len(pedestrians) != 3 or pedestrians[0] != clouds[0] or pedestrians[2] != 8):
            raise DatasetError(f"{path}: inconsistent CODD shapes {shapes}; expected [frames, vehicles, points, 4], "
                               "[frames, vehicles, 6], [frames, vehicles, 8], [frames, pedestrians, 8]")
        _check_sizes(path, datasets, clouds, pedestrians[1])
        return _Snippet(path, points_key, clouds[0], clouds[1], pedestrians[1])

    def close(self) -> None:
        """Close the open HDF5 files (they reopen on the next read)."""
        while self._handles:
            self._handles.popitem()[1].close()

    def __enter__(self) -> CODD:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------- frames

    @property
    def episodes(self) -> list[str]:
        """The snippet names (file stems), in order."""
        return list(self._snippets)

    snippets = episodes

    def episode_length(self, snippet: str) -> int:
        return self._snippet(snippet).frames

    def frame(self, snippet: str, index: int) -> Frame:
        """Frame ``index`` of a snippet, at time ``index / fps``."""
        info = self._snippet(snippet)
        if index < 0:
            index += info.frames
        if not 0 <= index < info.frames:
            raise IndexError(f"snippet {snippet!r} has {info.frames} frames, no frame {index}")
        handle = self._open(info.path)
        where = f"{info.path} (frame {index})"
        neighbour = index - 1 if index > 0 else min(index + 1, info.frames - 1)
        first = min(index, neighbour)
        try:
            datasets = _datasets(info.path, handle, info.points_key)
            clouds = datasets[info.points_key][index].astype(np.float32)
            raw_poses = datasets["lidar_pose"][first:max(index, neighbour) + 1].astype(np.float64)
            vehicle_rows = datasets["vehicle_boundingbox"][index].astype(np.float64)
            pedestrian_rows = datasets["pedestrian_boundingbox"][index].astype(np.float64)
        except DatasetError:
            raise
        except (OSError, KeyError, RuntimeError, ValueError) as error:
            raise DatasetError(f"{where}: unreadable data, truncated or corrupt file ({error})") from error
        poses_now, poses_then = raw_poses[index - first], raw_poses[neighbour - first]
        for name, rows in (("lidar_pose", raw_poses), ("vehicle_boundingbox", vehicle_rows),
                           ("pedestrian_boundingbox", pedestrian_rows)):
            if not np.isfinite(rows).all():
                raise DatasetError(f"{where}: {name} contains NaN or infinite values")
        present = np.flatnonzero(np.any(poses_now != 0, axis=1) | np.any(vehicle_rows != 0, axis=1))
        walking = np.flatnonzero(np.any(pedestrian_rows != 0, axis=1))

        poses = pose_from_carla(poses_now[:, [0, 1, 2, 5, 4, 3]])  # -> x, y, z, roll, yaw, pitch
        step = np.hypot(*(poses_now[:, :2] - poses_then[:, :2]).T)
        speeds = np.where(np.any(poses_then != 0, axis=1), step * self.fps, 0.0)
        rows = np.concatenate([vehicle_rows[present], pedestrian_rows[walking]])
        if np.any(rows[:, 5:8] < 0):
            raise DatasetError(f"{where}: a bounding box has a negative size")
        boxes = boxes_from_left_handed(
            np.concatenate([rows[:, :3], rows[:, 5:8], np.radians(rows[:, 3:4])], axis=1).reshape(-1, 7))
        ids = np.concatenate([present, info.vehicles + walking]).astype(np.int64)
        classes = np.repeat([VEHICLE, PEDESTRIAN], [len(present), len(walking)])

        cavs, num_points = {}, np.zeros((len(ids), len(present)), np.int64)
        measured = np.any(clouds[..., :3] != 0, axis=-1)  # the zero padding has x = y = z = 0
        for column, vehicle in enumerate(present.tolist()):
            points = finite_points(clouds[vehicle][measured[vehicle]], f"{where}, vehicle {vehicle}")
            points = points_from_left_handed(points)
            cavs[str(vehicle)] = CAV(str(vehicle), poses[vehicle], points, float(speeds[vehicle]), vehicle)
            num_points[:, column] = count_points_in_boxes(points, transform_boxes(boxes, invert_pose(poses[vehicle])))
        return Frame(index / self.fps, cavs, Objects(boxes, classes, ids, num_points))

    def _snippet(self, snippet: str) -> _Snippet:
        if snippet not in self._snippets:
            raise KeyError(f"no snippet {snippet!r}; snippets are {self.episodes}")
        return self._snippets[snippet]


def _datasets(path: Path, handle: h5py.File, points_key: str) -> dict[str, h5py.Dataset]:
    """The snippet's four datasets, each checked to hold its own real-valued data inside the file."""
    datasets = {}
    for key in (points_key, *_KEYS):
        dataset = datasets[key] = _own_dataset(path, handle, key)
        layout = dataset.id.get_create_plist().get_layout()
        if dataset.is_virtual or layout not in (h5d.COMPACT, h5d.CONTIGUOUS, h5d.CHUNKED):
            raise DatasetError(f"{path}: dataset {key} is virtual (it maps other files); a CODD snippet must "
                               "hold its own data")
        if dataset.external:
            raise DatasetError(f"{path}: dataset {key} keeps its data in external files "
                               f"({', '.join(str(entry[0]) for entry in dataset.external)}); a CODD snippet must "
                               "hold its own data")
        if dataset.dtype.kind not in "fiu":
            raise DatasetError(f"{path}: dataset {key} has dtype {dataset.dtype}; CODD stores real numbers "
                               "(float or integer)")
    return datasets


def _own_dataset(path: Path, handle: h5py.File, key: str) -> h5py.Dataset:
    """The dataset at ``key``, following soft links inside the file but never an external link (which would
    open another file: HDF5 resolves it on access, so each link is looked at before it is followed)."""
    node, pending, hops = handle, [key], 0
    while pending:
        name = pending.pop(0)
        if not isinstance(node, h5py.Group):
            raise DatasetError(f"{path}: {key} leads through {node.name}, which is not a group")
        link = node.get(name, getlink=True)
        if link is None:
            raise DatasetError(f"{path}: {key} leads to {name!r}, which does not exist in the file")
        if isinstance(link, h5py.HardLink):
            node = node[name]
        elif isinstance(link, h5py.SoftLink):
            hops += 1
            if hops > _MAX_SOFT_LINKS:
                raise DatasetError(f"{path}: {key} leads through more than {_MAX_SOFT_LINKS} soft links (a loop?)")
            if link.path.startswith("/"):
                node = handle
            pending = [part for part in link.path.split("/") if part and part != "."] + pending
        else:
            raise DatasetError(f"{path}: {key} is reached through an external link ({link.path!r} in "
                               f"{getattr(link, 'filename', '?')!r}); a CODD snippet must hold its own data")
    if not isinstance(node, h5py.Dataset):
        raise DatasetError(f"{path}: {key} is a {type(node).__name__}, not a dataset")
    return node


def _check_sizes(path: Path, datasets: dict[str, h5py.Dataset], clouds: tuple[int, ...], pedestrians: int) -> None:
    """Refuse shapes and chunks past the documented bounds before a frame read allocates them."""
    frames, vehicles, points = clouds[:3]
    for what, value, bound in (("frames", frames, MAX_FRAMES), ("vehicles", vehicles, MAX_VEHICLES),
                               ("pedestrians", pedestrians, MAX_PEDESTRIANS),
                               ("points in a frame (vehicles x points per cloud)", vehicles * points,
                                MAX_FRAME_POINTS)):
        if value > bound:
            raise DatasetError(f"{path}: the snippet declares {value} {what}, more than the {bound} a CODD "
                               f"snippet may hold (shape {clouds})")
    for key, dataset in datasets.items():
        if dataset.chunks is not None:
            chunk_bytes = int(np.prod(dataset.chunks, dtype=np.float64)) * dataset.dtype.itemsize
            if chunk_bytes > MAX_CHUNK_BYTES:
                raise DatasetError(f"{path}: dataset {key} has chunks {dataset.chunks} of {chunk_bytes} bytes, "
                                   f"more than {MAX_CHUNK_BYTES}")
