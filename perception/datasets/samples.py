"""Training and evaluation samples from recorded frames (OPV2V folders, ``coopenv export`` output, CODD files).

A sample is one receiver (the ego) and the CAVs that share with it, as :class:`perception.models.detector.Sample`:
clouds in each vehicle's own frame, poses centred on the ego (the world's axes, moved to the ego's sensor:
see :func:`group_poses`), and the ego's ground truth in its frame. How the group is
chosen follows the AdaFusion paper: in training a random ego and a random subset of the CAVs within
communication range, at most ``max_cav`` in all; at validation and test the first CAV is the ego and the
nearest CAVs in range join it, so every model sees the same groups. Ground truth is every object inside the
ego's range with a LiDAR point from some member of the group (``visibility="group"``), or from the ego
itself (``"ego"``, for single-vehicle training). Training groups can be held to at least ``min_cav`` CAVs
where the frame has them, and the partners' poses perturbed by a localisation error (``pose_noise``), which
moves only what the fusion warps with, never the ground truth (:func:`perturb_poses`). With ``delay_ms`` a
partner's data are those of an earlier frame of its episode, as the environment's latency delivers them
(:func:`perception.datasets.latency.delayed_frame`): its map and its pose of then, against the ego's ground
truth of now.

Augmentation (rotation about z, the mirror y -> -y, a uniform scale) acts on every member's cloud in its
own frame and conjugates the relative poses, so the group's views stay consistent with each other; see
:class:`Augmentation`.

:class:`StageCache` stores the backbone stage maps of every CAV of every frame, computed once by a frozen
backbone, so that training what comes after the backbone (the fusion models' fine-tuning) skips pillars and
convolutions; :class:`CachedStageDataset` draws the same groups from it.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from perception.datasets.common import DatasetError, EpisodeSequence
from perception.datasets.latency import delay_pair, delayed_frame
from perception.datasets.recordings import FrameSubset, open_recording
from perception.datasets.scene import Frame
from perception.models.config import DetectorConfig
from perception.models.orientation import into_map_frames, map_frames
from perception.models.structures import Sample
from perception.utils.geometry import as_pose, invert_pose, transform_boxes, wrap_angle

__all__ = ["open_frames", "SceneLayout", "fixed_group", "random_group", "group_ground_truth",
           "group_partner_only", "crop_to_range", "group_poses", "perturb_poses", "Augmentation", "build_sample",
           "CooperativeDataset", "CachedSample", "StageCache", "CachedStageDataset", "VISIBILITY"]

VISIBILITY = ("group", "ego")
_MANIFEST = "manifest.json"  # a stage cache's
CACHE_FORMAT = "coopenv-stage-cache/1"


# --------------------------------------------------------------------------------------------- frames


def open_frames(path: str | os.PathLike, frames: tuple[int | None, int | None] | None = None) -> FrameSubset:
    """The frames of the recording at ``path`` (any that :func:`perception.datasets.recordings.open_recording`
    recognises: CODD, OPV2V, a ``coopenv export`` folder or a folder of them, complete episodes only);
    ``frames`` keeps a window ``(start, stop)`` of every episode."""
    _, reader, episodes = open_recording(path)
    return FrameSubset([(reader, episodes, "")], frames)


# ----------------------------------------------------------------------------------------------- groups


@dataclass(frozen=True)
class SceneLayout:
    """What choosing a group and its ground truth needs of a frame, without the clouds: the CAVs' poses
    (n, 4, 4) and object ids (-1 for none), and the objects (world boxes, classes, ids, points per CAV)."""

    poses: np.ndarray
    cav_object_ids: np.ndarray
    boxes: np.ndarray
    classes: np.ndarray
    ids: np.ndarray
    num_points: np.ndarray

    @classmethod
    def from_frame(cls, frame: Frame) -> SceneLayout:
        cavs = list(frame.cavs.values())
        poses = np.stack([c.pose for c in cavs]) if cavs else np.zeros((0, 4, 4))
        own = np.array([-1 if c.object_id is None else c.object_id for c in cavs], np.int64)
        o = frame.objects
        return cls(poses, own, o.boxes, o.classes, o.ids, o.num_points)

    def __len__(self) -> int:
        return len(self.poses)


def _in_range(layout: SceneLayout, ego: int, communication_range: float) -> np.ndarray:
    """Indices of the other CAVs within ``communication_range`` metres of the ego, nearest first."""
    distance = np.hypot(*(layout.poses[:, :2, 3] - layout.poses[ego, :2, 3]).T)
    others = np.flatnonzero((distance <= communication_range) & (np.arange(len(layout)) != ego))
    return others[np.argsort(distance[others], kind="stable")]


def fixed_group(layout: SceneLayout, max_cav: int, communication_range: float, ego: int = 0) -> list[int]:
    """The evaluation group: the ego (the frame's first CAV) and its nearest CAVs in range, at most
    ``max_cav`` vehicles in all, nearest first."""
    if not 0 <= ego < len(layout):
        raise ValueError(f"ego {ego} is not one of the frame's {len(layout)} CAVs")
    return [ego, *_in_range(layout, ego, communication_range)[: max_cav - 1].tolist()]


def random_group(layout: SceneLayout, max_cav: int, communication_range: float,
                 rng: np.random.Generator, min_cav: int = 1) -> list[int]:
    """A training group: a random ego, then a random number (``min_cav`` to ``max_cav`` in all, sizes uniform)
    of random CAVs in its range. With ``min_cav`` > 1 the ego is drawn among the CAVs that have at least
    ``min_cav - 1`` others in range (among those with the most, if none has) and the group is as large as
    its range allows when that is less than ``min_cav``. ``min_cav = 1`` draws exactly what it always drew."""
    if len(layout) == 0:
        raise ValueError("a frame without CAVs has no group")
    if min_cav > 1:
        counts = np.array([len(_in_range(layout, k, communication_range)) for k in range(len(layout))])
        eligible = np.flatnonzero(counts >= min(min_cav, max_cav) - 1)
        if not len(eligible):
            eligible = np.flatnonzero(counts == counts.max())
        ego = int(eligible[rng.integers(len(eligible))])
    else:
        ego = int(rng.integers(len(layout)))
    candidates = _in_range(layout, ego, communication_range)
    largest = min(max_cav, 1 + len(candidates))
    size = int(rng.integers(min(min_cav, largest), largest + 1))
    partners = rng.choice(candidates, size=size - 1, replace=False) if size > 1 else []
    return [ego, *(int(p) for p in partners)]


def _group_objects(layout: SceneLayout, group: Sequence[int], visibility: str) -> np.ndarray:
    """(M,) which of the layout's objects are the group's ground truth: a LiDAR point from a member of the group
    (``"group"``) or from the ego (``"ego"``), and not the ego's own vehicle."""
    if visibility not in VISIBILITY:
        raise ValueError(f"visibility must be one of {VISIBILITY}, got {visibility!r}")
    if not len(layout.ids):
        return np.zeros(0, bool)
    members = list(group) if visibility == "group" else [group[0]]
    return (layout.num_points[:, members].sum(axis=1) > 0) & (layout.ids != layout.cav_object_ids[group[0]])


def group_ground_truth(layout: SceneLayout, group: Sequence[int], visibility: str = "group"
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (K, 7) in the ego's frame (``group[0]``) and labels (K,) of the objects with a LiDAR point from
    a member of the group (``"group"``) or from the ego (``"ego"``); not the ego's own box; not cropped."""
    keep = _group_objects(layout, group, visibility)
    boxes = transform_boxes(layout.boxes[keep], invert_pose(layout.poses[group[0]]))
    return boxes, layout.classes[keep]


def group_partner_only(layout: SceneLayout, group: Sequence[int], visibility: str = "group") -> np.ndarray:
    """(K,) bool over :func:`group_ground_truth`'s objects, in its order (not cropped): those the ego
    (``group[0]``) has no LiDAR point on, so that only other members see them (the partner-only
    objects; none with ``visibility="ego"``)."""
    return layout.num_points[_group_objects(layout, group, visibility), group[0]] == 0


def crop_to_range(boxes: np.ndarray, labels: np.ndarray, config: DetectorConfig) -> tuple[np.ndarray, np.ndarray]:
    """The boxes whose centre lies inside the preset's x, y range."""
    keep = config.in_range(boxes)
    return boxes[keep], labels[keep]


def group_poses(world_from_sensor: np.ndarray, lattice: float = 0.0) -> np.ndarray:
    """A group's poses (ego first) in the world's axes moved to the ego's sensor: the relative poses are the
    world's, and each pose keeps its heading in the world, which a preset with ``align_to_world`` turns its
    maps by (:mod:`perception.models.orientation`). With a ``lattice`` (the preset's ``map_lattice``) the move in x, y
    is the whole number of lattice cells nearest the ego's position, so every sensor keeps its offset from the
    world lattice its maps are centred on, and the ego sits within half a cell of the origin."""
    poses = np.array(world_from_sensor, dtype=np.float64, copy=True).reshape(-1, 4, 4)
    shift = poses[0, :3, 3].copy()
    if lattice:
        shift[:2] = lattice * np.round(shift[:2] / lattice)
    poses[:, :3, 3] -= shift
    return poses


def perturb_poses(poses: np.ndarray, metres: float, degrees: float, rng: np.random.Generator) -> np.ndarray:
    """A group's poses (n, 4, 4), ego first (left as it is), with a localisation error on every other member:
    its position moved by Gaussian errors of std ``metres`` along the poses' x and y axes, and its yaw turned
    about its own origin by one of std ``degrees``. Draws 2 (n - 1) then n - 1 normals."""
    out = np.array(poses, dtype=np.float64, copy=True).reshape(-1, 4, 4)
    n = len(out) - 1
    if n <= 0:
        return out
    shift = rng.normal(0.0, float(metres), size=(n, 2))
    yaw = np.radians(rng.normal(0.0, float(degrees), size=n))
    c, s = np.cos(yaw), np.sin(yaw)
    turn = np.zeros((n, 3, 3))
    turn[:, 0, 0], turn[:, 0, 1], turn[:, 1, 0], turn[:, 1, 1], turn[:, 2, 2] = c, -s, s, c, 1.0
    out[1:, :3, :3] = turn @ out[1:, :3, :3]
    out[1:, :2, 3] += shift
    return out


# ----------------------------------------------------------------------------------------- augmentation


@dataclass(frozen=True)
class Augmentation:
    """Random scene transforms T = s R_z(theta) M, with M the mirror y -> -y half of the time (OpenCOOD's
    defaults: theta in +-45 degrees, s in [0.95, 1.05]).

    T acts on every member's cloud in its own frame (p_k -> T p_k) and conjugates the relative poses
    (ego_from_k -> T ego_from_k T^-1, still a proper rigid transform: the scale cancels and M R M is a
    rotation), so a partner's points moved into the ego frame afterwards are T applied to them before.
    Boxes in the ego frame follow: centre -> T centre, sizes x s, yaw -> +-yaw + theta.
    """

    rotation: float = np.pi / 4
    mirror: float = 0.5
    scale: tuple[float, float] = (0.95, 1.05)

    def __post_init__(self):
        if not (self.rotation >= 0 and 0 <= self.mirror <= 1 and 0 < self.scale[0] <= self.scale[1]):
            raise ValueError(f"bad augmentation ranges: {self}")

    def draw(self, rng: np.random.Generator) -> tuple[float, bool, float]:
        """(theta, mirrored, scale) of one sample."""
        theta = float(rng.uniform(-self.rotation, self.rotation))
        mirrored = bool(rng.random() < self.mirror)
        scale = float(rng.uniform(*self.scale))
        return theta, mirrored, scale

    @staticmethod
    def matrix(theta: float, mirrored: bool, scale: float) -> np.ndarray:
        """The 4x4 matrix of T (its 3x3 part s R_z(theta) M, no translation)."""
        c, s = np.cos(theta), np.sin(theta)
        linear = scale * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.0, -1.0 if mirrored
                                                                                            else 1.0, 1.0])
        transform = np.eye(4)
        transform[:3, :3] = linear
        return transform

    @staticmethod
    def apply(clouds: Sequence[np.ndarray], ego_from: np.ndarray, boxes: np.ndarray, theta: float,
              mirrored: bool, scale: float) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """Transformed clouds (each in its own frame), relative poses ``ego_from`` (n, 4, 4) and ego-frame
        boxes (K, 7)."""
        transform = Augmentation.matrix(theta, mirrored, scale)
        linear = transform[:3, :3].astype(np.float32)
        moved = []
        for cloud in clouds:
            out = np.array(cloud, dtype=np.float32, copy=True)
            out[:, :3] = out[:, :3] @ linear.T
            moved.append(out)
        inverse = np.linalg.inv(transform)
        poses = transform[None] @ np.asarray(ego_from, np.float64) @ inverse[None]
        poses[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
        boxes = np.array(boxes, dtype=np.float64, copy=True).reshape(-1, 7)
        boxes[:, :3] = boxes[:, :3] @ transform[:3, :3].T
        boxes[:, 3:6] *= scale
        boxes[:, 6] = wrap_angle((-boxes[:, 6] if mirrored else boxes[:, 6]) + theta)
        return moved, as_pose(poses, "augmented poses"), boxes


# --------------------------------------------------------------------------------------------- samples


def _without_own_vehicle(points: np.ndarray, config: DetectorConfig) -> np.ndarray:
    """The cloud without the sensor vehicle's own footprint (dropped before augmentation turns it)."""
    if config.own_vehicle is None:
        return points
    return points[~config.on_own_vehicle(points)]


def build_sample(frame: Frame, group: Sequence[int], config: DetectorConfig, visibility: str = "group",
                 augmentation: Augmentation | None = None, rng: np.random.Generator | None = None) -> Sample:
    """The :class:`Sample` of ``group`` (indices into ``frame.cavs``, ego first): clouds in each member's
    frame, poses centred on the ego (:func:`group_poses`), ground truth in the ego's frame cropped to the
    preset's range, augmented if asked."""
    layout = SceneLayout.from_frame(frame)
    if not group or any(not 0 <= k < len(layout) for k in group) or len(set(group)) != len(group):
        raise ValueError(f"group {list(group)} must list distinct CAVs of the frame's {len(layout)}")
    cavs = list(frame.cavs.values())
    clouds = [_without_own_vehicle(cavs[k].points, config) for k in group]
    poses = group_poses(layout.poses[list(group)], config.map_lattice)
    boxes, labels = group_ground_truth(layout, group, visibility)
    if augmentation is not None:
        if rng is None:
            raise ValueError("augmentation needs a random generator rng")
        clouds, poses, boxes = augmentation.apply(clouds, poses, boxes, *augmentation.draw(rng))
    boxes, labels = crop_to_range(boxes, labels, config)
    return Sample(clouds, poses, boxes, labels)


class _GroupSampler:
    """What both datasets share: the group settings, checked once, the group of a sample (random when
    ``train``, at least ``min_cav`` CAVs where the frame allows; else the fixed evaluation group) and the
    pose noise of its partners (``pose_noise`` = (metres, degrees), :func:`perturb_poses`; (0, 0): none), with
    per-sample randomness from (seed, epoch, index): a sample is the same whatever order or process draws it,
    so a resumed run sees exactly the samples an uninterrupted one would. The noise has its own stream,
    (seed, epoch, index, 1), so turning it on changes neither the groups nor the augmentation drawn."""

    epoch: int = 0

    def _set_group_options(self, config: DetectorConfig, train: bool, visibility: str, max_cav: int | None,
                           seed: int, min_cav: int = 1, pose_noise: Sequence[float] = (0.0, 0.0),
                           delay_ms: Sequence[float] = (0.0, 0.0)) -> None:
        if visibility not in VISIBILITY:
            raise ValueError(f"visibility must be one of {VISIBILITY}, got {visibility!r}")
        self.config, self.train, self.visibility = config, train, visibility
        self.max_cav = config.max_cav if max_cav is None else int(max_cav)
        if not 1 <= self.max_cav <= config.max_cav:
            raise ValueError(f"max_cav must be in [1, {config.max_cav}], got {max_cav}")
        self.min_cav = int(min_cav)
        if not 1 <= self.min_cav <= self.max_cav:
            raise ValueError(f"min_cav must be in [1, max_cav = {self.max_cav}], got {min_cav}")
        self.pose_noise = tuple(float(v) for v in pose_noise)
        if len(self.pose_noise) != 2 or not all(np.isfinite(v) and v >= 0 for v in self.pose_noise):
            raise ValueError(f"pose_noise must be two non-negative numbers (metres, degrees), got {pose_noise}")
        self.delay_ms = delay_pair(delay_ms)
        self.seed = int(seed)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng((self.seed, self.epoch, int(index)))

    def _group(self, layout: SceneLayout, rng: np.random.Generator) -> list[int]:
        if self.train:
            return random_group(layout, self.max_cav, self.config.communication_range, rng, self.min_cav)
        return fixed_group(layout, self.max_cav, self.config.communication_range)

    def _noisy(self, poses: np.ndarray, index: int) -> np.ndarray:
        """``poses`` with the partners' localisation error of sample ``index`` (``poses`` itself without noise)."""
        if not any(self.pose_noise):
            return poses
        rng = np.random.default_rng((self.seed, self.epoch, int(index), 1))
        return perturb_poses(poses, *self.pose_noise, rng)

    def _delays(self, index: int, partners: int) -> np.ndarray:
        """Each partner's latency in seconds for sample ``index``, uniform in ``delay_ms`` (its own stream,
        (seed, epoch, index, 2), so turning it on changes nothing else drawn)."""
        rng = np.random.default_rng((self.seed, self.epoch, int(index), 2))
        return rng.uniform(*self.delay_ms, partners) / 1000.0


class CooperativeDataset(_GroupSampler, Dataset):
    """Samples of recorded frames, one per frame: random groups of ``min_cav`` to ``max_cav`` CAVs (and
    augmentation, if given) when ``train``, else the fixed evaluation group. ``max_cav`` defaults to the
    preset's (1: the ego alone). ``pose_noise`` (metres, degrees) perturbs the partners' relative poses after
    augmentation (the clouds and the ground truth stay exact)."""

    def __init__(self, frames: EpisodeSequence, config: DetectorConfig, train: bool = True,
                 visibility: str = "group", augmentation: Augmentation | None = None, max_cav: int | None = None,
                 seed: int = 0, min_cav: int = 1, pose_noise: Sequence[float] = (0.0, 0.0)):
        self._set_group_options(config, train, visibility, max_cav, seed, min_cav, pose_noise)
        self.frames = frames
        self.augmentation = augmentation if train else None

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> Sample:
        frame = self.frames[int(index)]
        rng = self._rng(index)
        layout = SceneLayout.from_frame(frame)
        group = self._group(layout, rng)
        sample = build_sample(frame, group, self.config, self.visibility, self.augmentation, rng)
        if any(self.pose_noise):
            sample = Sample(sample.clouds, self._noisy(sample.poses, index), sample.gt_boxes, sample.gt_labels)
        return sample


# ------------------------------------------------------------------------------------------ stage cache


@dataclass
class CachedSample:
    """A group's cached backbone stage maps (per stage, (n, C, H, W) float16, ego first), its poses centred
    on the ego (:func:`group_poses`, with the partners' localisation error if asked), the ego's cropped ground
    truth, and the frames the maps were cached in (``map_frames``, :mod:`perception.models.orientation`; None: sensor
    frames)."""

    stages: list[np.ndarray]
    poses: np.ndarray
    gt_boxes: np.ndarray
    gt_labels: np.ndarray
    map_frames: np.ndarray | None = None
    gt_partner_only: np.ndarray | None = None  # (K,) bool: which gt_boxes only partners see (group_partner_only)


class StageCache:
    """Backbone stage maps of every CAV of every frame of a recording: raw float16 files read through memory
    maps (shapes in the manifest) and the frames' layouts, in a folder written atomically (temp folder, then
    rename) and tagged with the backbone checkpoint's checksum and the frames it holds."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        try:
            self.manifest = json.loads((self.folder / _MANIFEST).read_text())
        except (OSError, ValueError) as error:
            raise DatasetError(f"{self.folder}: not a stage cache ({error})") from error
        if not isinstance(self.manifest, dict) or self.manifest.get("format") != CACHE_FORMAT:
            raise DatasetError(f"{self.folder}: not a stage cache (format {CACHE_FORMAT!r} expected)")
        with np.load(self.folder / "layout.npz", allow_pickle=False) as layout:
            self._layout = {key: layout[key] for key in layout.files}
        n_maps = self._layout["poses"].shape[0]
        self.stages = []
        for k, shape in enumerate(self.manifest["shapes"]):
            path = self.folder / f"stage{k}.bin"
            expected = n_maps * int(np.prod(shape)) * 2
            if not path.is_file() or path.stat().st_size != expected:
                raise DatasetError(f"{path}: missing or not {expected} bytes ({n_maps} float16 maps of {shape})")
            self.stages.append(np.memmap(path, dtype=np.float16, mode="r", shape=(n_maps, *shape)))

    def __len__(self) -> int:
        return len(self._layout["map_offsets"]) - 1

    def layout(self, index: int) -> SceneLayout:
        """The layout of frame ``index``."""
        m0, m1 = self._layout["map_offsets"][index:index + 2]
        o0, o1 = self._layout["object_offsets"][index:index + 2]
        return SceneLayout(self._layout["poses"][m0:m1], self._layout["cav_object_ids"][m0:m1],
                           self._layout["boxes"][o0:o1], self._layout["classes"][o0:o1],
                           self._layout["ids"][o0:o1], self._layout["num_points"][o0:o1, : m1 - m0])

    def maps(self, index: int, members: Sequence[int]) -> list[np.ndarray]:
        """Per stage, the (len(members), C, H, W) maps of frame ``index``'s CAVs ``members``."""
        return self.maps_at(self.row_offset(index) + np.asarray(members, dtype=np.int64))

    def row_offset(self, index: int) -> int:
        """The map row of frame ``index``'s first CAV."""
        return int(self._layout["map_offsets"][index])

    def maps_at(self, rows: Sequence[int]) -> list[np.ndarray]:
        """Per stage, the maps of the given rows (a frame's first row, :meth:`row`, plus the CAV's column)."""
        rows = np.asarray(rows, dtype=np.int64)
        return [np.asarray(stage[rows]) for stage in self.stages]

    @property
    def has_timing(self) -> bool:
        """Whether the cache knows its frames' timestamps and episodes (caches built before latency did not)."""
        return "timestamps" in self._layout and "episode_starts" in self._layout

    def timestamp(self, index: int) -> float:
        return float(self._layout["timestamps"][index])

    def episode_start(self, index: int) -> int:
        return int(self._layout["episode_starts"][index])

    def row(self, index: int, object_id: int) -> int | None:
        """The map row of the CAV whose own object is ``object_id`` in frame ``index`` (None: not there)."""
        m0, m1 = self._layout["map_offsets"][index:index + 2]
        hits = np.flatnonzero(self._layout["cav_object_ids"][m0:m1] == object_id)
        return int(m0 + hits[0]) if object_id >= 0 and len(hits) else None

    def pose_at(self, row: int) -> np.ndarray:
        return self._layout["poses"][row]

    @classmethod
    def build(cls, folder: str | os.PathLike, frames: EpisodeSequence, detector, tag: dict,
              progress: bool = True) -> StageCache:
        """Encode every CAV of ``frames`` with ``detector``'s pillar encoder and backbone stages (eval mode, no
        gradients) into ``folder``; ``tag`` (JSON-able: checkpoint checksum, data path) is stored with it.
        An existing cache with the same tag is reused; one with another tag is refused."""
        from tqdm import tqdm

        folder = Path(folder)
        tag = json.loads(json.dumps(tag))  # as the manifest will hold it (lists, not tuples)
        if (folder / _MANIFEST).is_file():
            cache = cls(folder)
            if cache.manifest.get("tag") != tag:
                raise DatasetError(f"{folder} caches other frames or another backbone ({cache.manifest.get('tag')}"
                                   f" vs {tag}); remove it or choose another folder")
            return cache
        layouts, timestamps, shapes = [], [], None
        temp = folder.with_name(f".{folder.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
        temp.mkdir(parents=True)
        try:
            detector.eval()
            with contextlib.ExitStack() as files:
                handles = None
                for frame in tqdm(frames, total=len(frames), desc="cache backbone stages", disable=not progress):
                    layouts.append(SceneLayout.from_frame(frame))
                    timestamps.append(frame.timestamp)
                    if not frame.cavs:
                        continue
                    clouds = [torch.from_numpy(np.array(c.points, np.float32)).to(detector.device)
                              for c in frame.cavs.values()]
                    clouds = into_map_frames(detector.config, clouds, map_frames(
                        detector.config, np.stack([c.pose for c in frame.cavs.values()])))
                    with torch.no_grad():
                        stages = detector.backbone.stages(detector.encoder(clouds))
                    if handles is None:
                        shapes = [list(s.shape[1:]) for s in stages]
                        handles = [files.enter_context(open(temp / f"stage{k}.bin", "wb")) for k in range(len(stages))]
                    for handle, stage in zip(handles, stages, strict=True):
                        handle.write(np.ascontiguousarray(stage.cpu().numpy(), dtype=np.float16).tobytes())
            starts = ([frames.episode_start(i) for i in range(len(layouts))] if isinstance(frames, EpisodeSequence)
                      else list(range(len(layouts))))  # frames without episodes: no frame has a past
            _save_layouts(temp / "layout.npz", layouts, timestamps, starts)
            manifest = {"format": CACHE_FORMAT, "tag": tag, "frames": len(layouts),
                        "maps": sum(len(lay) for lay in layouts), "shapes": shapes or []}
            (temp / _MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
            os.replace(temp, folder)
        finally:
            if temp.exists():
                shutil.rmtree(temp)
        return cls(folder)


def _save_layouts(path: Path, layouts: Sequence[SceneLayout], timestamps: Sequence[float],
                  episode_starts: Sequence[int]) -> None:
    widest = max((len(layout) for layout in layouts), default=0)
    padded = [np.pad(lay.num_points, ((0, 0), (0, widest - lay.num_points.shape[1]))) for lay in layouts]
    np.savez(path,
             map_offsets=np.cumsum([0] + [len(lay) for lay in layouts]),
             object_offsets=np.cumsum([0] + [len(lay.ids) for lay in layouts]),
             poses=np.concatenate([lay.poses for lay in layouts]).reshape(-1, 4, 4),
             cav_object_ids=np.concatenate([lay.cav_object_ids for lay in layouts]).astype(np.int64),
             boxes=np.concatenate([lay.boxes for lay in layouts]).reshape(-1, 7),
             classes=np.concatenate([lay.classes for lay in layouts]).astype(np.int64),
             ids=np.concatenate([lay.ids for lay in layouts]).astype(np.int64),
             num_points=np.concatenate(padded).reshape(-1, widest).astype(np.int64),
             timestamps=np.asarray(timestamps, np.float64), episode_starts=np.asarray(episode_starts, np.int64))


class CachedStageDataset(_GroupSampler, Dataset):
    """:class:`CooperativeDataset`'s groups drawn from a :class:`StageCache` (no augmentation: the maps are
    fixed). ``train``: random groups; else the fixed evaluation group. ``min_cav`` and ``pose_noise`` as in
    :class:`CooperativeDataset` (the same groups and the same pose errors for the same seed, epoch and index;
    cheap here, since poses enter only at the warp). ``delay_ms = (low, high)``: each partner's map and pose
    are those of the frame a message of a latency uniform in that range carries
    (:func:`perception.datasets.latency.delayed_frame`)."""

    def __init__(self, cache: StageCache, config: DetectorConfig, train: bool = True, visibility: str = "group",
                 max_cav: int | None = None, seed: int = 0, min_cav: int = 1,
                 pose_noise: Sequence[float] = (0.0, 0.0), delay_ms: Sequence[float] = (0.0, 0.0)):
        self._set_group_options(config, train, visibility, max_cav, seed, min_cav, pose_noise, delay_ms)
        if any(self.delay_ms) and not cache.has_timing:
            raise DatasetError(f"{cache.folder}: this stage cache has no timestamps (built by an older version); "
                               "delay_ms needs them: remove it and let training rebuild it")
        self.cache = cache

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, index: int) -> CachedSample:
        index = int(index)
        layout = self.cache.layout(index)
        rng = self._rng(index)
        group = self._group(layout, rng)
        boxes, labels = group_ground_truth(layout, group, self.visibility)
        inside = self.config.in_range(boxes)  # crop_to_range, keeping the partner-only flags aligned
        boxes, labels = boxes[inside], labels[inside]
        partner_only = group_partner_only(layout, group, self.visibility)[inside]
        rows = self.cache.row_offset(index) + np.asarray(group, dtype=np.int64)
        world = layout.poses[list(group)]
        if any(self.delay_ms) and len(group) > 1:  # (rows and world are this sample's own arrays)
            first = self.cache.episode_start(index)
            for p, delay in enumerate(self._delays(index, len(group) - 1), start=1):
                sender = int(layout.cav_object_ids[group[p]])
                j = delayed_frame(self.cache.timestamp, first, index, delay,
                                  lambda f, sender=sender: self.cache.row(f, sender) is not None)
                if j != index:
                    rows[p] = self.cache.row(j, sender)
                    world[p] = self.cache.pose_at(rows[p])
        poses = group_poses(world, self.config.map_lattice)
        return CachedSample(self.cache.maps_at(rows), self._noisy(poses, index), boxes, labels,
                            map_frames(self.config, poses), partner_only)
