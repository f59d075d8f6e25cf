"""Record episodes of a frame source as OPV2V folders (``coopenv export``), resumably.

:func:`export` records any :class:`~coopenv.sources.base.FrameSource`; :func:`export_scenes` is the body of
``coopenv export`` (and of each part of ``coopenv coop-synth``): live highway-env scenes with simulated LiDARs.

Layout: ``<out>/<scenario>_seed<seed>/<cav>/<tick>.pcd|.yaml`` (see :mod:`perception.datasets.opv2v`) and
``<out>/manifest.json`` with the settings, each episode's seed and state, and the package versions.
Episode ``k`` is reset with ``seed + k``.

Arguments are checked, and the first unfinished episode's source is built and reset, before anything is
written: settings the source refuses leave no manifest behind, so the corrected command starts afresh. So is
``out`` (:func:`check_out`): a file, a non-empty folder without a manifest, or a folder holding a symbolic link
anywhere below it (a resumed export would write through it, outside ``out``) is refused; and so is a Ray
``address`` that is not HOST:PORT or that nothing answers at within a few seconds.
Every file is written atomically (temp file, then rename) and each CAV's yaml comes after its cloud, so a
frame is complete when every CAV of it has its yaml. A re-run with the same settings skips finished
episodes, replays the unfinished one from its seed (traffic is deterministic for a seed), skips its
complete frames and redoes a half-written one; leftover temp files are removed. A re-run with other
settings into the same folder is refused.

With ``ray=True`` every unfinished episode is a Ray task (:mod:`coopenv.cluster`: this machine, or the cluster at
``address``) that writes its own folder as above, while this process alone writes the manifest, recording each
episode as its task completes: the files are those of a serial run, and an interrupted or failed run resumes
the same way. On a cluster, ``out`` must be a folder every node sees (a shared file system).
"""

from __future__ import annotations

import itertools
import json
import os
import platform
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from importlib import metadata
from pathlib import Path

import numpy as np
from tqdm import tqdm

from coopenv.cluster import RayAddressError, check_address, ray_session, require_ray
from coopenv.sources.base import FrameSource
from perception.datasets.opv2v import ENCODINGS, TICKS_PER_SECOND, frame_written, write_frame
from perception.datasets.recordings import EPISODE_NAME, MANIFEST, read_manifest
from perception.datasets.scene import Frame
from perception.utils.io import atomic_write, remove_temporaries
from perception.utils.validation import integer

__all__ = ["RAY_TASKS", "ExportError", "export", "export_scenes", "object_speeds", "episode_name", "check_out"]

FORMAT = "opv2v"
_PACKAGES = ("coopenv", "numpy", "torch", "gymnasium", "highway-env", "embreex", "pypcd4", "h5py", "pyyaml", "tqdm")
_SETTINGS = ("format", "scenario", "frames_per_episode", "seed", "encoding", "preset")
RAY_TASKS = "exporting episodes as Ray tasks (--ray)"  # what needs Ray, as its error names it


class ExportError(ValueError):
    """The export's arguments are invalid or conflict with what the output folder already holds."""


def _integer(value, name: str, minimum: int) -> int:
    """:func:`perception.utils.validation.integer`, its error an :class:`ExportError`."""
    try:
        return integer(value, name, minimum)
    except ValueError as error:
        raise ExportError(str(error)) from None


def episode_name(scenario: str, seed: int) -> str:
    """The folder of the episode reset with ``seed``."""
    return f"{scenario}_seed{seed}"


def package_versions() -> dict[str, str | None]:
    """Versions of Python and of the packages that shape the output (None where not installed)."""
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for package in _PACKAGES:
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    return versions


def object_speeds(frame: Frame, before: Frame | None, after: Frame | None) -> dict[int, float]:
    """Ground speed (m/s) of each object of ``frame`` from its displacement since ``before`` or, for an
    object new in ``frame``, until ``after``; objects seen in neither are left out."""
    speeds: dict[int, float] = {}
    for other in (before, after):
        if other is None or other.timestamp == frame.timestamp:
            continue
        _, here, there = np.intersect1d(frame.objects.ids, other.objects.ids, return_indices=True)
        distance = np.hypot(*(frame.objects.boxes[here, :2] - other.objects.boxes[there, :2]).T)
        for object_id, speed in zip(frame.objects.ids[here].tolist(),
                                    (distance / abs(frame.timestamp - other.timestamp)).tolist(), strict=True):
            speeds.setdefault(object_id, speed)
    return speeds


def _episode_frames(source: FrameSource, seed: int, frames: int, first: Frame | None = None) -> Iterator[Frame]:
    yield source.reset(seed=seed) if first is None else first
    for _ in range(frames - 1):
        if source.remaining == 0:
            return
        yield source.step()


def _not_an_export(out: Path) -> str | None:
    """Why the non-empty folder ``out`` is no export (None: it holds a manifest)."""
    return None if os.path.lexists(out / MANIFEST) else f"holds no {MANIFEST}"


def check_out(out: str | os.PathLike, unrelated: Callable[[Path], str | None] = _not_an_export) -> Path:
    """``out`` as a Path, after checking that a run may write there: a new or empty folder, or one that is its own
    (``unrelated(out)`` says why a non-empty folder is not, None if it is), holding only plain files and folders:
    a symbolic link (or a FIFO, a device) below it is refused, since a resumed run would write through it,
    outside ``out``. ``ExportError`` naming the path otherwise; nothing is written."""
    out = Path(out)
    if os.path.lexists(out) and not out.is_dir():
        raise ExportError(f"--out {out} is not a folder; choose an empty or new folder")
    if not out.exists():
        return out
    if any(out.iterdir()) and (reason := unrelated(out)) is not None:
        raise ExportError(f"{out} is not empty and {reason}; choose an empty or new folder")
    pending = [out]
    while pending:
        with os.scandir(pending.pop()) as entries:
            for entry in entries:
                if entry.is_symlink():
                    raise ExportError(f"{entry.path} is a symbolic link: an output folder may hold only its own "
                                      f"files and folders (a resumed run would write through it, outside {out})")
                if entry.is_dir(follow_symlinks=False):
                    pending.append(Path(entry.path))
                elif not entry.is_file(follow_symlinks=False):
                    raise ExportError(f"{entry.path} is neither a regular file nor a folder: an output folder may "
                                      "hold only its own files and folders")
    return out


def _write_manifest(out: Path, manifest: dict) -> None:
    text = (json.dumps(manifest, indent=2) + "\n").encode()
    atomic_write(out / MANIFEST, lambda handle: handle.write(text))


def export(make_source: Callable[[], FrameSource], out: str | os.PathLike, *, scenario: str, episodes: int,
           frames: int, seed: int = 0, preset: Mapping | None = None, encoding: str = "binary_compressed",
           progress: bool = True, ray: bool = False, address: str | None = None) -> dict:
    """Write ``episodes`` episodes of ``frames`` frames from fresh sources (``make_source()``, one per
    episode) under ``out``; returns the manifest. ``preset`` (JSON-able) records how the source was built.
    ``ray``: the episodes as Ray tasks, on the cluster at ``address`` (None: this machine); ``make_source``
    must then pickle (cloudpickle takes closures)."""
    episodes, frames, seed = (_integer(episodes, "episodes", 1), _integer(frames, "frames", 1),
                              _integer(seed, "seed", 0))
    if encoding not in ENCODINGS:
        raise ExportError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
    if not isinstance(scenario, str) or not EPISODE_NAME.fullmatch(scenario):
        raise ExportError(f"scenario {scenario!r} must be a plain name (letters, digits, _ . -)")
    if address is not None and not ray:
        raise ExportError(f"address {address!r} is the Ray cluster of ray=True; set ray=True or leave it out")
    if ray:
        require_ray(RAY_TASKS)
        try:
            check_address(address)  # seconds, not the minutes ray.init waits on an address nobody answers at
        except RayAddressError as error:
            raise ExportError(str(error)) from None
    out = check_out(out)
    settings = {"format": FORMAT, "scenario": scenario, "frames_per_episode": frames, "seed": seed,
                "encoding": encoding, "preset": json.loads(json.dumps(dict(preset or {})))}
    manifest = _resume(out, settings)
    known = {episode["name"]: episode for episode in manifest["episodes"]}
    wanted = []
    for k in range(episodes):
        name = episode_name(scenario, seed + k)
        wanted.append(known.setdefault(name, {"name": name, "seed": seed + k, "frames": 0, "complete": False}))
    manifest["episodes"] = list(known.values())
    pending = [episode for episode in wanted if not episode["complete"]]
    started = _start(make_source, pending[0]) if pending else None  # before anything is written
    out.mkdir(parents=True, exist_ok=True)
    _write_manifest(out, manifest)

    with tqdm(total=episodes * frames, unit="frame", desc=f"export {scenario}", disable=not progress) as bar:
        bar.update(frames * (len(wanted) - len(pending)))
        if not ray:
            for episode in pending:
                written = _record_episode(make_source, out / episode["name"], episode, frames, encoding, bar, started)
                started = None
                episode.update(frames=written, complete=True)
                _write_manifest(out, manifest)
        elif pending:
            _record_on_ray(make_source, out, manifest, pending, frames, encoding, bar, address)
    return manifest


def _record_episode(make_source: Callable[[], FrameSource], folder: Path, episode: dict, frames: int, encoding: str,
                    bar=None, started: tuple[FrameSource, Frame] | None = None) -> int:
    """Write one episode into ``folder`` from a fresh source (or the one ``started``), after removing the temp
    files a killed run left there; returns the number of frames it has."""
    source, first = started or _start(make_source, episode)
    if folder.exists():
        remove_temporaries(folder)
    return _export_episode(source, folder, episode["seed"], frames, encoding, bar or tqdm(disable=True), first)


def _record_on_ray(make_source: Callable[[], FrameSource], out: Path, manifest: dict, pending: list[dict], frames: int,
                   encoding: str, bar, address: str | None) -> None:
    """Record the ``pending`` episodes as Ray tasks, marking each complete in the manifest as its task returns.
    A failed task does not stop the others: once they are done (their episodes recorded), its error is raised."""
    with ray_session(address, RAY_TASKS) as ray:
        record = ray.remote(num_cpus=1)(_record_episode)
        tasks = {record.remote(make_source, out.resolve() / episode["name"], episode, frames, encoding): episode
                 for episode in pending}
        error: BaseException | None = None
        try:
            while tasks:
                [done], _ = ray.wait(list(tasks))
                episode = tasks.pop(done)
                try:
                    written = ray.get(done)
                except ray.exceptions.RayError as failure:
                    error = error or getattr(failure, "cause", None) or failure
                    continue
                episode.update(frames=written, complete=True)
                _write_manifest(out, manifest)
                bar.update(frames)
        finally:
            for task in tasks:  # interrupted: stop the rest (a write cut short leaves only a temp file)
                ray.cancel(task)
    if error is not None:
        raise error


def export_scenes(out: str | os.PathLike, *, scenario: str = "intersection", episodes: int = 1, frames: int = 100,
                  seed: int = 0, cavs: int = 4, lidar: int | str = 32, encoding: str = "binary_compressed",
                  frame_rate: int = 10, substeps: int = 1, pedestrians: int | None = None,
                  env_config: dict | None = None, progress: bool = True, ray: bool = False,
                  address: str | None = None) -> dict:
    """``coopenv export``: ``episodes`` live episodes of ``scenario`` (a
    :class:`~coopenv.sources.highway.HighwaySource` with ``cavs`` LiDAR vehicles, the ``lidar`` channels
    preset 16 / 32 / 64, ``frame_rate`` frames a second of ``substeps`` simulation steps each, ``pedestrians``
    (None: the scenario's), ``env_config`` merged into highway-env's) written under ``out``, resumably (see
    :func:`export`); episode ``k`` is reset with ``seed + k``. With ``progress``, a progress bar and a closing
    line of what was written; ``ray``, ``address``: episodes as Ray tasks (see :func:`export`). Returns the
    manifest; ``ExportError`` on invalid settings."""
    from coopenv.lidar import PRESETS, LidarSimulator
    from coopenv.sources.highway import HighwaySource
    from coopenv.sources.scenarios import SCENARIOS

    if scenario not in SCENARIOS:
        raise ExportError(f"scenario must be one of {', '.join(sorted(SCENARIOS))}, got {scenario!r}")
    episodes, frames, cavs = _integer(episodes, "episodes", 1), _integer(frames, "frames", 1), _integer(cavs, "cavs", 1)
    frame_rate, substeps = _integer(frame_rate, "frame_rate", 1), _integer(substeps, "substeps", 1)
    seed = _integer(seed, "seed", 0)
    if pedestrians is not None:
        pedestrians = _integer(pedestrians, "pedestrians", 0)
    if TICKS_PER_SECOND % frame_rate:
        rates = ", ".join(str(rate) for rate in range(1, TICKS_PER_SECOND + 1) if TICKS_PER_SECOND % rate == 0)
        raise ExportError(f"frame_rate must divide {TICKS_PER_SECOND} (one of {rates}): OPV2V file names are "
                          f"CARLA ticks of 1/{TICKS_PER_SECOND} s, got {frame_rate}")
    if pedestrians and SCENARIOS[scenario].sidewalks is None:
        raise ExportError(f"pedestrians must be 0 for {scenario!r}, which has no sidewalks, got {pedestrians}")
    if env_config is not None and not isinstance(env_config, dict):
        raise ExportError(f"env_config must be a dict (a JSON object), got {type(env_config).__name__}")
    lidar = str(lidar)
    if lidar not in PRESETS:
        raise ExportError(f"lidar must be one of the presets {', '.join(PRESETS)}, got {lidar!r}")

    def make_source():
        return HighwaySource(scenario=scenario, n_cavs=cavs, seed=seed, episode_frames=frames,
                             lidar=LidarSimulator.preset(lidar), frame_rate=frame_rate, substeps=substeps,
                             n_pedestrians=pedestrians, env_config=env_config)

    start = time.perf_counter()
    preset = {"source": "coopenv.sources.highway.HighwaySource", "cavs": cavs, "frame_rate": frame_rate,
              "lidar": {"preset": lidar, **PRESETS[lidar]}}
    # Recorded only when set, so that the manifests of earlier exports (10 Hz, scenario defaults) still match.
    for key, value in (("substeps", substeps), ("pedestrians", pedestrians), ("env_config", env_config)):
        if value is not None and not (key == "substeps" and value == 1):
            preset[key] = value
    manifest = export(make_source, out, scenario=scenario, episodes=episodes, frames=frames, seed=seed,
                      preset=preset, encoding=encoding, progress=progress, ray=ray, address=address)
    if progress:
        names = {episode_name(scenario, seed + k) for k in range(episodes)}
        written = sum(episode["frames"] for episode in manifest["episodes"] if episode["name"] in names)
        print(f"{episodes} episode(s), {written} frames in {out} ({time.perf_counter() - start:.1f} s)")
    return manifest


def _resume(out: Path, settings: dict) -> dict:
    """The manifest to continue: the existing one if its settings match, a new one if there is none."""
    if not os.path.lexists(out / MANIFEST):  # check_out has refused a non-empty folder without one
        return {**settings, "versions": package_versions(), "episodes": []}
    manifest = read_manifest(out)
    differing = [key for key in _SETTINGS if manifest.get(key) != settings[key]]
    if differing:
        raise ExportError(f"{out} holds an export with other settings ({', '.join(differing)}): "
                         f"{ {key: manifest.get(key) for key in differing} }; choose another folder")
    if manifest.get("versions") != package_versions():
        warnings.warn(f"{out}: resuming an export made with other package versions ({manifest.get('versions')})",
                      stacklevel=3)
    return manifest


def _start(make_source: Callable[[], FrameSource], episode: dict) -> tuple[FrameSource, Frame]:
    """A fresh source and the first frame of ``episode``; ``ExportError`` if the source refuses the settings
    (e.g. more CAVs than its traffic has), so that the caller can check before writing anything."""
    try:
        source = make_source()
        return source, source.reset(seed=episode["seed"])
    except (ValueError, TypeError) as error:
        raise ExportError(f"cannot start episode {episode['name']} with these settings: {error}") from error


def _export_episode(source: FrameSource, folder: Path, seed: int, frames: int, encoding: str, bar,
                    first: Frame | None = None) -> int:
    """Write one episode (``first``: its first frame, already made), skipping frames already complete; returns
    the number of frames it has."""
    window: list[Frame | None] = [None]  # previous, current, next: speeds need both neighbours
    count = 0
    for frame in itertools.chain(_episode_frames(source, seed, frames, first), [None]):
        window.append(frame)
        if len(window) < 3:
            continue
        before, current, after = window
        if not frame_written(current, folder):
            write_frame(current, folder, object_speeds=object_speeds(current, before, after), encoding=encoding)
        count += 1
        bar.update(1)
        window.pop(0)
    bar.update(frames - count)  # an episode that ended early
    return count
