"""OPV2V: read and write the OPV2V / OpenCOOD folder format.

Layout: ``<root>/<scenario>/<cav>/<tick>.pcd`` and ``<tick>.yaml``, where ``root`` is a split folder
(``train``, ``validate``, ``test``) or one scenario folder. File names are CARLA tick numbers: the simulator
steps 0.05 s and OPV2V saves every second tick (10 Hz), so ``000068`` and ``000070`` are 0.1 s apart and a
frame's timestamp is ``tick * 0.05`` s. Only ``<digits>.yaml`` files count (``*_additional*`` and camera
files are ignored). The ego is the lowest CAV id (negative ids, roadside units, come last).

Each CAV's yaml holds ``lidar_pose`` ``[x, y, z, roll, yaw, pitch]`` (CARLA world, degrees, left-handed),
``ego_speed`` (km/h) and ``vehicles``: per object ``location``, ``center`` (added to it in world axes),
``extent`` (HALF the size), ``angle`` ``[roll, yaw, pitch]`` in degrees and ``speed`` (km/h); a CAV lists
only objects with at least one point from its LiDAR. Clouds are in the CAV's LiDAR frame, left-handed.
The reader converts all of it into the internal right-handed frame; the writer converts back.

What the writer adds (OpenCOOD-style tools ignore keys and PCD fields they do not know):

- ``pedestrians``: pedestrians, laid out like ``vehicles`` (OPV2V has none);
- ``lidar_points`` in each object entry: the number of points this CAV got on the object (without it the
  reader counts the CAV's points inside the box, at least 1 since the object is listed);
- ``ego_vehicle``: ``{id: entry}``, the CAV's own box (OPV2V has it only in the other CAVs' files);
- ``cav_id``: the CAV's id when it differs from its folder name (folders are the vehicle's object id, as
  in OPV2V, so that the other CAVs list it under the folder's name);
- PCD fields ``x y z intensity rgb``: ``intensity`` at full precision, and ``rgb`` (uint32, red =
  intensity x 255) where Open3D-based readers such as OpenCOOD's ``pcd_to_np`` (colour channel 0) find it.

Bad input: a missing, truncated or corrupt file raises :class:`DatasetError` naming it; points with NaN or
infinite coordinates are dropped with a :class:`DatasetWarning` giving their number; an empty cloud gives a
CAV without points; a CAV folder without yaml files is skipped with a warning; a file or folder that
resolves outside the root (a symbolic link) is refused, and so is a yaml or PCD that is not a regular file (a
FIFO would block the reader), before it is opened. A PCD header must agree with itself (one SIZE, TYPE
and COUNT entry per field, WIDTH x HEIGHT = POINTS) and with its data (exactly POINTS points, at most
:data:`MAX_PCD_POINTS`). Sizes are checked before anything is built: a yaml file over
:data:`MAX_YAML_BYTES` bytes, or whose nodes (aliases expanded) exceed :data:`MAX_YAML_NODES` or nest
deeper than :data:`MAX_YAML_DEPTH`, is refused, so that a few anchors and aliases cannot expand into
millions of numbers; object ids must fit int64 and a stored ``lidar_points`` must be a whole number up to
:data:`MAX_POINT_COUNT`.
"""

from __future__ import annotations

import os
import re
import struct
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from pypcd4 import Encoding, MetaData, PointCloud

from perception.datasets.common import (
    DatasetError,
    DatasetWarning,
    EpisodeSequence,
    count_points_in_boxes,
    finite_points,
    inside_root,
    regular_file,
)
from perception.datasets.scene import CAV, PEDESTRIAN, VEHICLE, Frame, Objects
from perception.utils.geometry import (
    boxes_from_left_handed,
    boxes_to_left_handed,
    invert_pose,
    points_from_left_handed,
    points_to_left_handed,
    pose_from_carla,
    pose_to_carla,
    transform_boxes,
)
from perception.utils.io import MAX_YAML_BYTES, MAX_YAML_DEPTH, MAX_YAML_NODES, atomic_write, read_yaml

__all__ = ["OPV2V", "write_frame", "frame_written", "read_pcd", "write_pcd", "TICK", "TICKS_PER_SECOND", "ENCODINGS",
           "MAX_YAML_BYTES", "MAX_YAML_NODES", "MAX_YAML_DEPTH", "MAX_POINT_COUNT", "MAX_PCD_POINTS"]

TICKS_PER_SECOND = 20  # CARLA's 0.05 s step
TICK = 1.0 / TICKS_PER_SECOND
KMH_PER_MS = 3.6
ENCODINGS = ("binary_compressed", "binary", "ascii")
SECTIONS = {"vehicles": VEHICLE, "pedestrians": PEDESTRIAN}
_STAMP_FILE = re.compile(r"(\d+)\.yaml")
_INTEGER = re.compile(r"-?\d+")
# The C build of PyYAML's SafeDumper when present (same safe subset of YAML, ~10x faster).
_SAFE_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
MAX_POINT_COUNT = 2**31 - 1  # a stored lidar_points count
_INT64 = np.iinfo(np.int64)
MAX_PCD_POINTS = 1 << 24  # an OPV2V cloud holds ~100k points; a 128-channel LiDAR sweep a few million
_PCD_HEADER_LINES = 10  # pypcd4 reads the header up to DATA or this many lines
_PCD_VALUES = 1024  # values per point (the sum of COUNT): pypcd4 makes one dtype field of each
_PCD_LINE_BYTES = 1 << 16  # longest header line read
_PCD_FIELDS = ("x", "y", "z", "intensity", "rgb")
_PCD_TYPES = (np.float32, np.float32, np.float32, np.float32, np.uint32)


# ----------------------------------------------------------------------------------------------- files


def read_pcd(path: str | os.PathLike) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity of a PCD file (ascii, binary or binary_compressed), as stored.

    Intensity comes from an ``intensity`` field, else from the red channel of ``rgb`` / ``rgba`` (how
    OPV2V stores it), else it is 0. Points with NaN or infinite coordinates are dropped with a warning.
    """
    if not os.path.lexists(path):
        raise DatasetError(f"missing point cloud {path}")
    regular_file(path)  # before any open: a FIFO would block it
    try:
        _check_pcd_header(path)
        cloud = PointCloud.from_path(path)
    except FileNotFoundError:
        raise DatasetError(f"missing point cloud {path}") from None
    except DatasetError:
        raise
    except Exception as error:  # pypcd4 and numpy raise many kinds on a corrupt file; name the file instead
        raise DatasetError(f"{path}: unreadable PCD file ({type(error).__name__}: {error})") from error
    data, meta = np.atleast_1d(cloud.pc_data), cloud.metadata  # ascii with one point gives a 0-d array
    if len(data) != meta.points:
        problem = "truncated PCD file" if len(data) < meta.points else "PCD data longer than its header says"
        raise DatasetError(f"{path}: {problem}: the header announces {meta.points} points, the data holds "
                           f"{len(data)}")
    names = data.dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise DatasetError(f"{path}: PCD file without x, y, z fields (fields: {', '.join(names)})")
    points = np.empty((len(data), 4), np.float32)
    for column, name in enumerate("xyz"):
        points[:, column] = data[name]
    if "intensity" in names:
        points[:, 3] = data["intensity"]
    elif "rgb" in names or "rgba" in names:
        packed = np.ascontiguousarray(data["rgb" if "rgb" in names else "rgba"])
        points[:, 3] = ((packed.view(np.uint32) >> 16) & 0xFF) / np.float32(255.0)
    else:
        points[:, 3] = 0.0
    return finite_points(points, path)


def _check_pcd_header(path: str | os.PathLike) -> None:
    """Check a PCD header against itself and against the bytes after it, before pypcd4 allocates what it
    declares: one SIZE, TYPE and COUNT entry per field, WIDTH x HEIGHT = POINTS <= :data:`MAX_PCD_POINTS`,
    and binary data holding exactly POINTS points (pypcd4 would ignore the rest or shift the columns)."""
    with open(path, "rb") as handle:
        lines: list[str] = []
        for raw in iter(lambda: handle.readline(_PCD_LINE_BYTES), b""):  # as pypcd4 reads it
            if len(raw) == _PCD_LINE_BYTES and not raw.endswith(b"\n"):
                raise DatasetError(f"{path}: not a PCD file (a header line longer than {_PCD_LINE_BYTES} bytes)")
            line = raw.decode("utf-8").strip()
            if line and not line.startswith("#"):
                lines.append(line)
                if line.startswith("DATA") or len(lines) >= _PCD_HEADER_LINES:
                    break
        meta = MetaData.parse_header(lines)
        lengths = {key.upper(): len(getattr(meta, key)) for key in ("fields", "size", "type", "count")}
        if len(set(lengths.values())) != 1:
            raise DatasetError(f"{path}: the PCD header's entries do not match the fields: "
                               + ", ".join(f"{count} {key}" for key, count in lengths.items()))
        if sum(meta.count) > _PCD_VALUES:
            raise DatasetError(f"{path}: the PCD header declares {sum(meta.count)} values per point (COUNT), more "
                               f"than {_PCD_VALUES}")
        if meta.width * meta.height != meta.points:
            raise DatasetError(f"{path}: the PCD header announces {meta.points} points but WIDTH x HEIGHT is "
                               f"{meta.width} x {meta.height}")
        if meta.points > MAX_PCD_POINTS:
            raise DatasetError(f"{path}: the PCD header announces {meta.points} points, more than the "
                               f"{MAX_PCD_POINTS} a cloud may hold")
        point_bytes = meta.build_dtype().itemsize
        expected, remaining = meta.points * point_bytes, os.fstat(handle.fileno()).st_size - handle.tell()
        if meta.data == Encoding.ASCII:
            if meta.points == 0 and handle.read(1 << 16).strip():
                raise DatasetError(f"{path}: PCD data longer than its header says: the header announces 0 points")
        elif meta.data == Encoding.BINARY:
            if remaining < expected or remaining >= expected + point_bytes:
                problem = "truncated PCD file" if remaining < expected else "PCD data longer than its header says"
                raise DatasetError(f"{path}: {problem}: the header announces {meta.points} points of {point_bytes} "
                                   f"bytes, the data holds {remaining} bytes")
        elif remaining >= 8 or meta.points:
            sizes = handle.read(8)
            if len(sizes) < 8:
                raise DatasetError(f"{path}: truncated PCD file: no compressed data")
            compressed, uncompressed = struct.unpack("II", sizes)  # as pypcd4 reads them
            if uncompressed != expected:
                raise DatasetError(f"{path}: the PCD header announces {meta.points} points of {point_bytes} bytes "
                                   f"({expected} bytes), the compressed data holds {uncompressed} bytes")
            if compressed > remaining - 8:
                raise DatasetError(f"{path}: truncated PCD file: {compressed} compressed bytes announced, "
                                   f"{remaining - 8} present")


def write_pcd(path: str | os.PathLike, points, encoding: str = "binary_compressed") -> Path:
    """Write (N, 4) x, y, z, intensity points (as given, no change of frame) to a PCD file, atomically."""
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must have shape (N, 4), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("points contains NaN or infinite values")
    red = np.rint(np.clip(points[:, 3], 0.0, 1.0) * 255.0).astype(np.uint32) << np.uint32(16)
    columns = [np.ascontiguousarray(points[:, i]) for i in range(4)] + [red]
    cloud = PointCloud.from_points(columns, _PCD_FIELDS, _PCD_TYPES)
    return atomic_write(path, lambda handle: cloud.save(handle, encoding=Encoding(encoding)))


def write_yaml(path: str | os.PathLike, content: dict) -> Path:
    """Write a mapping of plain Python values as yaml, atomically."""
    text = yaml.dump(content, Dumper=_SAFE_DUMPER, sort_keys=False, default_flow_style=None).encode()
    return atomic_write(path, lambda handle: handle.write(text))


def _vectors(values: Sequence, length: int, what: str, path) -> np.ndarray:
    """(K, length) finite float64 array from K yaml lists; DatasetError naming ``what`` and the file."""
    try:
        array = np.asarray(values, dtype=np.float64).reshape(-1, length) if len(values) == 0 else \
            np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise DatasetError(f"{path}: {what} must be lists of {length} numbers") from error
    if array.shape != (len(values), length):
        raise DatasetError(f"{path}: {what} must be lists of {length} numbers")
    if not np.isfinite(array).all():
        raise DatasetError(f"{path}: {what} contains NaN or infinite values")
    return array


def _object_id(key, path) -> int:
    """An object id of a yaml section, an integer (or digits) that fits int64."""
    if isinstance(key, bool) or not isinstance(key, int | str) or not _INTEGER.fullmatch(str(key)):
        raise DatasetError(f"{path}: object id {key!r} is not an integer")
    if not _INT64.min <= int(key) <= _INT64.max:
        raise DatasetError(f"{path}: object id {key!r} is out of range (a 64-bit integer)")
    return int(key)


def _point_count(entry: dict, path) -> int:
    """An entry's stored ``lidar_points`` (-1 where absent): a whole number from 0 to :data:`MAX_POINT_COUNT`."""
    value = entry.get("lidar_points", -1)
    if isinstance(value, bool) or not isinstance(value, int | float) or not -1 <= value <= MAX_POINT_COUNT \
            or value != round(value):
        raise DatasetError(f"{path}: lidar_points must be a whole number from 0 to {MAX_POINT_COUNT}, got {value!r}")
    return int(value)


# ------------------------------------------------------------------------------------------- conversion


def boxes_from_entries(section, path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ids (K,), internal boxes (K, 7) and stored point counts (K,) (-1 where absent) of a yaml object
    mapping ``{id: {location, center, extent, angle, ...}}``."""
    if section is None:
        section = {}
    if not isinstance(section, dict) or not all(isinstance(entry, dict) for entry in section.values()):
        raise DatasetError(f"{path}: an object section must map ids to entries")
    ids = np.array([_object_id(key, path) for key in section], dtype=np.int64)
    entries = list(section.values())
    for key in ("location", "center", "extent", "angle"):
        if any(key not in entry for entry in entries):
            raise DatasetError(f"{path}: an object entry lacks {key!r}")
    location = _vectors([entry["location"] for entry in entries], 3, "location", path)
    center = _vectors([entry["center"] for entry in entries], 3, "center", path)
    extent = _vectors([entry["extent"] for entry in entries], 3, "extent", path)
    angle = _vectors([entry["angle"] for entry in entries], 3, "angle", path)
    if np.any(extent < 0):
        raise DatasetError(f"{path}: negative extent")
    left_handed = np.concatenate([location + center, 2.0 * extent, np.radians(angle[:, 1:2])], axis=1)
    counts = np.array([_point_count(entry, path) for entry in entries], dtype=np.int64)
    return ids, boxes_from_left_handed(left_handed.reshape(-1, 7)), counts


def entries_from_boxes(ids, boxes, speeds_kmh, counts) -> dict:
    """The yaml object mapping for internal boxes: inverse of :func:`boxes_from_entries`. ``location`` is
    the bottom centre (CARLA's actor location) and ``center`` lifts it to the box centre."""
    carla = boxes_to_left_handed(np.asarray(boxes, dtype=np.float64).reshape(-1, 7))
    section = {}
    for object_id, box, speed, count in zip(ids, carla, speeds_kmh, counts, strict=True):
        half = box[3:6] / 2.0
        section[int(object_id)] = {
            "location": [float(box[0]), float(box[1]), float(box[2] - half[2])],
            "center": [0.0, 0.0, float(half[2])],
            "extent": half.tolist(),
            "angle": [0.0, float(np.degrees(box[6])), 0.0],
            "speed": float(speed),
            "lidar_points": int(count),
        }
    return section


def frame_stamp(timestamp: float) -> str:
    """The OPV2V file stem (zero-padded CARLA tick) of a timestamp in seconds."""
    tick = int(round(timestamp * TICKS_PER_SECOND))
    if tick < 0 or abs(tick / TICKS_PER_SECOND - timestamp) > 1e-6:
        raise ValueError(f"frame timestamp {timestamp} s is not a non-negative multiple of {TICK} s, which "
                         "OPV2V file names (CARLA ticks) require")
    return f"{tick:06d}"


def cav_folders(frame: Frame) -> dict[str, str]:
    """Folder name of each CAV: its object id (OPV2V's convention), else its id if that is an integer."""
    folders = {}
    for cav_id, cav in frame.cavs.items():
        if cav.object_id is not None:
            folders[cav_id] = str(cav.object_id)
        elif _INTEGER.fullmatch(cav_id):
            folders[cav_id] = cav_id
        else:
            raise ValueError(f"CAV {cav_id!r} has neither an object id nor an integer id to name its OPV2V "
                             "folder after")
    if len(set(folders.values())) != len(folders):
        raise ValueError(f"two CAVs would share an OPV2V folder: {folders}")
    return folders


def _cav_order(name: str) -> tuple:
    """Sort key: non-negative integer ids ascending (the lowest is the ego), negative ones (roadside units)
    after them, other names last."""
    if _INTEGER.fullmatch(name):
        number = int(name)
        return (0, number, "") if number >= 0 else (1, -number, "")
    return (2, 0, name)


# ----------------------------------------------------------------------------------------------- writer


def write_frame(frame: Frame, scenario_dir: str | os.PathLike, *, object_speeds: Mapping[int, float] | None = None,
                encoding: str = "binary_compressed") -> list[Path]:
    """Write one frame as OPV2V files under ``scenario_dir``: per CAV ``<folder>/<tick>.pcd``, then its
    ``.yaml`` (each atomic; the yaml comes last, so a CAV whose yaml exists is complete).

    As in OPV2V, a CAV's file lists the objects it has points on, so an object no CAV sees (and that is no
    CAV's own box) is not stored. ``object_speeds`` (m/s by object id) fills each entry's ``speed``; a CAV's
    own box takes the CAV's speed and an object without a known speed gets 0. Returns the paths written.
    """
    if not isinstance(frame, Frame):
        raise ValueError(f"frame must be a Frame, got {type(frame).__name__}")
    object_speeds = dict(object_speeds or {})
    stamp, folders, objects = frame_stamp(frame.timestamp), cav_folders(frame), frame.objects
    own = {cav.object_id: cav for cav in frame.cavs.values() if cav.object_id is not None}
    for object_id in own:
        matches = np.flatnonzero(objects.ids == object_id)
        if len(matches) and objects.classes[matches[0]] != VEHICLE:
            raise ValueError(f"object {object_id} is a CAV's own box but not of the vehicle class")
    speeds = np.array([own[i].speed if i in own else float(object_speeds.get(int(i), 0.0)) for i in objects.ids])
    if not np.isfinite(speeds).all():
        raise ValueError("object_speeds contains NaN or infinite values")
    written = []
    for column, (cav_id, cav) in enumerate(frame.cavs.items()):
        folder = Path(scenario_dir) / folders[cav_id]
        written.append(write_pcd(folder / f"{stamp}.pcd", points_to_left_handed(cav.points), encoding))
        content = _cav_yaml(frame, cav, column, speeds)
        if folders[cav_id] != cav_id:
            content["cav_id"] = cav_id
        written.append(write_yaml(folder / f"{stamp}.yaml", content))
    return written


def _cav_yaml(frame: Frame, cav: CAV, column: int, speeds: np.ndarray) -> dict:
    objects = frame.objects
    lidar_pose = (pose_to_carla(cav.pose) + 0.0).tolist()  # + 0.0 turns -0.0 into 0.0
    is_own = objects.ids == cav.object_id if cav.object_id is not None else np.zeros(len(objects), bool)
    vehicle_pose = lidar_pose
    if is_own.any():
        box = boxes_to_left_handed(objects.boxes[is_own])[0]
        vehicle_pose = [float(box[0]), float(box[1]), float(box[2] - box[5] / 2), 0.0, float(np.degrees(box[6])), 0.0]
    counts = objects.num_points[:, column]
    content = {
        "lidar_pose": lidar_pose,
        "ego_speed": cav.speed * KMH_PER_MS,
        "true_ego_pos": vehicle_pose,
        "predicted_ego_pos": list(vehicle_pose),
    }
    for section, class_id in SECTIONS.items():
        keep = (objects.classes == class_id) & (counts > 0) & ~is_own
        content[section] = entries_from_boxes(objects.ids[keep], objects.boxes[keep], speeds[keep] * KMH_PER_MS,
                                              counts[keep])
    content["ego_vehicle"] = entries_from_boxes(objects.ids[is_own], objects.boxes[is_own],
                                                speeds[is_own] * KMH_PER_MS, counts[is_own])
    return content


def frame_written(frame: Frame, scenario_dir: str | os.PathLike) -> bool:
    """Whether every CAV of ``frame`` has its yaml (written last) and its cloud under ``scenario_dir``."""
    stamp, scenario_dir = frame_stamp(frame.timestamp), Path(scenario_dir)
    return all((scenario_dir / folder / f"{stamp}{suffix}").is_file()
               for folder in cav_folders(frame).values() for suffix in (".yaml", ".pcd"))


# ----------------------------------------------------------------------------------------------- reader


@dataclass
class _Scenario:
    path: Path
    cav_stamps: dict[str, set[str]]  # CAV folder -> file stems, folders in CAV order
    stamps: list[str] = field(default_factory=list)


@dataclass
class _CAVRecord:
    cav_id: str
    pose: np.ndarray
    points: np.ndarray
    speed: float
    listed: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]  # (class, ids, boxes, stored counts)
    own_id: int | None
    yaml_path: Path


class OPV2V(EpisodeSequence):
    """OPV2V frames under ``root`` (a split folder or one scenario), in scenario then time order.

    ``len`` / indexing / iteration give :class:`~perception.datasets.scene.Frame` objects; :attr:`episodes` lists the
    scenarios and :meth:`frame` reads one frame of one scenario.
    """

    kind = "OPV2V"

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"OPV2V root {self.root} is not a folder")
        if _is_scenario(self.root):
            candidates = [self.root]
        else:
            candidates = sorted(p for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))
        self._scenarios: dict[str, _Scenario] = {}
        for path in candidates:
            scenario = self._index_scenario(path)
            if scenario.stamps:
                self._scenarios[path.name] = scenario
        if not self._scenarios:
            raise DatasetError(f"{self.root}: no OPV2V scenario (<scenario>/<cav>/<tick>.yaml) found")

    def _index_scenario(self, path: Path) -> _Scenario:
        inside_root(path, self.root)
        cav_stamps = {}
        for cav_dir in sorted((p for p in path.iterdir() if p.is_dir() and not p.name.startswith(".")),
                              key=lambda p: _cav_order(p.name)):
            inside_root(cav_dir, self.root)
            stamps = {match.group(1) for name in os.listdir(cav_dir) if (match := _STAMP_FILE.fullmatch(name))}
            if stamps:
                cav_stamps[cav_dir.name] = stamps
            else:
                warnings.warn(f"{cav_dir}: CAV folder without <tick>.yaml files, skipped", DatasetWarning,
                              stacklevel=3)
        union = set().union(*cav_stamps.values()) if cav_stamps else set()
        return _Scenario(path, cav_stamps, sorted(union, key=int))

    @property
    def episodes(self) -> list[str]:
        """The scenario names, in order."""
        return list(self._scenarios)

    scenarios = episodes

    def timestamps(self, scenario: str) -> list[str]:
        """The file stems (CARLA ticks) of a scenario's frames, in time order."""
        return list(self._scenario(scenario).stamps)

    def episode_length(self, scenario: str) -> int:
        return len(self._scenario(scenario).stamps)

    def frame(self, scenario: str, index: int) -> Frame:
        """Frame ``index`` of a scenario. A CAV takes part if it has a yaml for that tick."""
        stamps = self._scenario(scenario).stamps
        if not -len(stamps) <= index < len(stamps):
            raise IndexError(f"scenario {scenario!r} has {len(stamps)} frames, no frame {index}")
        return self.read_frame(scenario, stamps[index])

    def read_frame(self, scenario: str, stamp: str) -> Frame:
        """The frame of a scenario at a file stem such as ``"000068"``."""
        info = self._scenario(scenario)
        records = [self._read_cav(info.path / folder, folder, stamp)
                   for folder, stamps in info.cav_stamps.items() if stamp in stamps]
        if not records:
            raise KeyError(f"scenario {scenario!r} has no frame {stamp!r}")
        return _assemble(records, int(stamp) / TICKS_PER_SECOND)

    def _scenario(self, scenario: str) -> _Scenario:
        if scenario not in self._scenarios:
            raise KeyError(f"no scenario {scenario!r} under {self.root}; scenarios are {self.episodes}")
        return self._scenarios[scenario]

    def _read_cav(self, folder_path: Path, folder: str, stamp: str) -> _CAVRecord:
        yaml_path = folder_path / f"{stamp}.yaml"
        pcd_path = folder_path / f"{stamp}.pcd"
        content = read_yaml(regular_file(yaml_path, self.root), DatasetError)
        if not os.path.lexists(pcd_path):
            raise DatasetError(f"missing point cloud {pcd_path} (its yaml {yaml_path.name} exists)")
        regular_file(pcd_path, self.root)  # named as listed (a link to a FIFO is refused as the link)
        points = points_from_left_handed(read_pcd(inside_root(pcd_path, self.root)))
        if "lidar_pose" not in content:
            raise DatasetError(f"{yaml_path}: no lidar_pose")
        pose = pose_from_carla(_vectors([content["lidar_pose"]], 6, "lidar_pose", yaml_path)[0])
        speed = _vectors([[content.get("ego_speed", 0.0)]], 1, "ego_speed", yaml_path)[0, 0] / KMH_PER_MS
        listed = [(class_id, *boxes_from_entries(content.get(section), yaml_path))
                  for section, class_id in SECTIONS.items()]
        own_ids, own_boxes, own_counts = boxes_from_entries(content.get("ego_vehicle"), yaml_path)
        if len(own_ids) > 1:
            raise DatasetError(f"{yaml_path}: ego_vehicle holds {len(own_ids)} boxes, at most 1 allowed")
        listed.append((VEHICLE, own_ids, own_boxes, own_counts))
        cav_id = content.get("cav_id", folder)
        if not isinstance(cav_id, str) or not cav_id:
            raise DatasetError(f"{yaml_path}: cav_id must be a non-empty string")
        own_id = int(own_ids[0]) if len(own_ids) else (int(folder) if _INTEGER.fullmatch(folder) else None)
        return _CAVRecord(cav_id, pose, points, float(speed), listed, own_id, yaml_path)


def _is_scenario(path: Path) -> bool:
    """Whether ``path`` holds CAV folders with ``<tick>.yaml`` files (rather than scenario folders)."""
    for child in path.iterdir():
        if child.is_dir() and not child.name.startswith("."):
            if any(_STAMP_FILE.fullmatch(name) for name in os.listdir(child)):
                return True
    return False


def _assemble(records: list[_CAVRecord], timestamp: float) -> Frame:
    """One Frame from the CAVs' files: objects are the union of what the CAVs list (the first listing of
    an id wins), and ``num_points`` holds the stored counts or, without them, the points in each box."""
    first: dict[int, tuple[int, np.ndarray, Path]] = {}
    for record in records:
        for class_id, ids, boxes, _ in record.listed:
            for object_id, box in zip(ids.tolist(), boxes, strict=True):
                seen = first.setdefault(object_id, (class_id, box, record.yaml_path))
                if seen[0] != class_id:
                    raise DatasetError(f"{record.yaml_path}: object {object_id} is listed as another class in "
                                       f"{seen[2]}")
    ids = np.array(sorted(first), dtype=np.int64)
    row = {object_id: i for i, object_id in enumerate(ids.tolist())}
    boxes = np.array([first[i][1] for i in ids.tolist()]).reshape(-1, 7)
    classes = np.array([first[i][0] for i in ids.tolist()], dtype=np.int64)
    num_points = np.zeros((len(ids), len(records)), np.int64)
    cavs = {}
    for column, record in enumerate(records):
        for _, listed_ids, _, stored in record.listed:
            rows = np.array([row[i] for i in listed_ids.tolist()], dtype=np.int64)
            num_points[rows, column] = stored
            missing = rows[stored < 0]
            if len(missing):
                local = transform_boxes(boxes[missing], invert_pose(record.pose))
                num_points[missing, column] = np.maximum(count_points_in_boxes(record.points, local), 1)
        if record.cav_id in cavs:
            raise DatasetError(f"{record.yaml_path}: CAV id {record.cav_id!r} is used by two folders")
        object_id = record.own_id if record.own_id in row else None
        cavs[record.cav_id] = CAV(record.cav_id, record.pose, record.points, record.speed, object_id)
    return Frame(timestamp, cavs, Objects(boxes, classes, ids, num_points))
