"""coop-synth: the cooperative-perception benchmark this project generates, ``coopenv coop-synth --out DIR``.

Every split is a set of ``coopenv export`` runs from fixed seeds (listed in :data:`SPLITS`), written to
``DIR/<split>/<scenario>/`` as OPV2V folders with their manifests;
``perception.datasets.samples.open_frames(DIR/<split>)`` reads a split as one sequence. Re-running the command
resumes (finished episodes are skipped).

- ``train``, ``validate``, ``test``: intersections (buildings and street furniture at the corners,
  pedestrians on the sidewalks and crosswalks, denser traffic than highway-env's default) and highways
  (noise barriers and trees, denser traffic), 5 CAVs each;
- ``heldout``: roundabouts, a scenario type no training frame shows (the analogue of OPV2V's Culver City
  for domain adaptation): another road layout and other occluders, vehicles only, 4 CAVs.

Frames are 0.5 s apart (highway-env simulates at 10 Hz and every fifth step is recorded), so neighbouring
frames differ more than at OPV2V's 10 Hz; episodes are 30 frames (15 s), short enough that the CAVs, which
start near each other, mostly stay within communication range. A 32-channel LiDAR (OPV2V's).
"""

from __future__ import annotations

import json
import os
import shlex
import time
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Part", "SPLITS", "generate"]

_INTERSECTION = {"initial_vehicle_count": 25, "spawn_probability": 0.9}
_HIGHWAY = {"vehicles_density": 2.0, "vehicles_count": 40}


@dataclass(frozen=True)
class Part:
    """One ``coopenv export`` run of a split: ``episodes`` episodes of ``scenario`` from ``seed`` on."""

    scenario: str
    episodes: int
    seed: int
    cavs: int = 5
    frames: int = 30
    env_config: dict | None = None

    def export_arguments(self, split_folder: str | os.PathLike) -> dict:
        """The keyword arguments of :func:`coopenv.export.export_scenes` that write this part under
        ``split_folder``: what :meth:`argv` asks ``coopenv export`` for (``env_config`` with its keys sorted,
        as its JSON in the command line has them)."""
        env_config = json.loads(json.dumps(self.env_config, sort_keys=True)) if self.env_config else None
        return dict(out=str(Path(split_folder) / self.scenario), scenario=self.scenario, episodes=self.episodes,
                    frames=self.frames, seed=self.seed, cavs=self.cavs, lidar=32, encoding="binary_compressed",
                    frame_rate=2, substeps=5, pedestrians=None, env_config=env_config)

    def argv(self, split_folder: str | os.PathLike) -> list[str]:
        """The ``coopenv export`` arguments that write this part under ``split_folder``."""
        argv = ["export", "--scenario", self.scenario, "--episodes", str(self.episodes), "--frames",
                str(self.frames), "--seed", str(self.seed), "--cavs", str(self.cavs), "--lidar", "32",
                "--frame-rate", "2", "--substeps", "5", "--out", str(Path(split_folder) / self.scenario)]
        if self.env_config:
            argv += ["--env-config", json.dumps(self.env_config, sort_keys=True)]
        return argv


SPLITS: dict[str, tuple[Part, ...]] = {
    "train": (Part("intersection", 40, 0, env_config=_INTERSECTION), Part("highway", 16, 1000, env_config=_HIGHWAY)),
    "validate": (Part("intersection", 4, 10000, env_config=_INTERSECTION),
                 Part("highway", 2, 11000, env_config=_HIGHWAY)),
    "test": (Part("intersection", 10, 20000, env_config=_INTERSECTION),
             Part("highway", 4, 21000, env_config=_HIGHWAY)),
    "heldout": (Part("roundabout", 10, 30000, cavs=4),),
}


def _not_a_benchmark(out: Path) -> str | None:
    """Why the non-empty folder ``out`` is no coop-synth benchmark (None: it holds only split folders of part
    folders, each part an export that ``coopenv export`` checks in turn)."""
    for split in out.iterdir():
        if split.name not in SPLITS or not split.is_dir():
            return f"holds {split.name!r}, which is no split of coop-synth ({', '.join(SPLITS)})"
        parts = {part.scenario for part in SPLITS[split.name]}
        for part in split.iterdir():
            if part.name not in parts or not part.is_dir():
                return f"holds {split.name}/{part.name}, which is no part of split {split.name!r}"
    return None


def generate(out: str | os.PathLike, splits: Sequence[str] | None = None, ray: bool = False,
             address: str | None = None) -> None:
    """Write (or resume) the given splits (default all) of coop-synth under ``out``; with ``ray``, each part's
    episodes as Ray tasks in one Ray session (on the cluster at ``address``, None: this machine). ``out`` must be
    new, empty or a coop-synth benchmark, and ``address`` must answer, or SystemExit says why before anything is
    written."""
    from coopenv.cluster import RayAddressError, RayMissing, check_address, ray_session, require_ray
    from coopenv.export import RAY_TASKS, ExportError, check_out, export_scenes

    start = time.perf_counter()
    on_ray = {"ray": True} if ray else {}  # the session below holds the address; serial parts as their argv says
    try:
        check_out(out, _not_a_benchmark)  # as coopenv export checks its --out, before anything is written
        if ray:
            require_ray(RAY_TASKS)
            check_address(address)
    except (ExportError, RayMissing, RayAddressError) as error:
        raise SystemExit(f"coopenv coop-synth: {error}") from None
    with ExitStack() as session:
        if ray:
            session.enter_context(ray_session(address, RAY_TASKS))
        for split in splits or SPLITS:
            for part in SPLITS[split]:
                print(f"coop-synth {split}: coopenv {shlex.join(part.argv(Path(out) / split))}", flush=True)
                try:
                    export_scenes(**part.export_arguments(Path(out) / split), **on_ray)
                except ExportError as error:
                    raise SystemExit(f"coopenv export: {error}") from error
    print(f"coop-synth in {out} ({time.perf_counter() - start:.0f} s)")
