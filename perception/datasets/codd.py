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

Bad input: a missing, truncated or corrupt file, a missing dataset or inconsistent shapes raise
:class:`DatasetError` naming the file; NaN or infinite points are dropped with a :class:`DatasetWarning`;
a NaN pose or box raises.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from perception.datasets.common import DatasetError, EpisodeSequence, count_points_in_boxes, finite_points, inside_root
from perception.geometry import (
    boxes_from_left_handed,
    invert_pose,
    points_from_left_handed,
    pose_from_carla,
    transform_boxes,
)
from perception.scene import CAV, PEDESTRIAN, VEHICLE, Frame, Objects

__all__ = ["CODD", "FPS"]

FPS = 5.0
SUFFIXES = (".hdf5", ".h5")
_POINT_KEYS = ("point_cloud", "pointcloud")
_OPEN_FILES = 8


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
        if path.is_file():
            self.root, files = path.parent, [path]
        elif path.is_dir():
            self.root = path
            files = sorted(p for p in path.iterdir() if p.suffix in SUFFIXES and not p.name.startswith("."))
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
            handle = h5py.File(inside_root(path, self.root), "r")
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
        points_key = next((key for key in _POINT_KEYS if key in handle), None)
        missing = [key for key in ("lidar_pose", "vehicle_boundingbox", "pedestrian_boundingbox") if key not in handle]
        if points_key is None or missing:
            missing = ([] if points_key else ["point_cloud"]) + missing
            raise DatasetError(f"{path}: not a CODD snippet, missing dataset(s) {', '.join(missing)}")
        shapes = {key: handle[key].shape for key in (points_key, "lidar_pose", "vehicle_boundingbox",
                                                     "pedestrian_boundingbox")}
        clouds, poses = shapes[points_key], shapes["lidar_pose"]
        vehicles, pedestrians = shapes["vehicle_boundingbox"], shapes["pedestrian_boundingbox"]
        if (len(clouds) != 4 or clouds[3] != 4 or poses != clouds[:2] + (6,) or vehicles != clouds[:2] + (8,)
                or len(pedestrians) != 3 or pedestrians[0] != clouds[0] or pedestrians[2] != 8):
            raise DatasetError(f"{path}: inconsistent CODD shapes {shapes}; expected [frames, vehicles, points, 4], "
                               "[frames, vehicles, 6], [frames, vehicles, 8], [frames, pedestrians, 8]")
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
            clouds = handle[info.points_key][index].astype(np.float32)
            raw_poses = handle["lidar_pose"][first:max(index, neighbour) + 1].astype(np.float64)
            vehicle_rows = handle["vehicle_boundingbox"][index].astype(np.float64)
            pedestrian_rows = handle["pedestrian_boundingbox"][index].astype(np.float64)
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
