import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from coopenv.export import ExportError, export, object_speeds
from perception.datasets.opv2v import OPV2V
from perception.datasets.recordings import MANIFEST
from perception.datasets.scene import CAV, Frame, Objects
from perception.utils.geometry import pose_matrix
from tests.perception.test_opv2v import assert_frames_match

ROOT = Path(__file__).resolve().parents[2]


class FakeSource:
    """Synthetic traffic for the FrameSource protocol: boxes moving at constant velocity, the first
    ``n_cavs`` vehicles carry LiDARs (random clouds); everything is a function of (seed, step)."""

    def __init__(self, n_cavs: int = 2, length: int | None = None, points: int = 200, period: float = 0.1):
        self.n_cavs, self.length, self.points, self.period = n_cavs, length, points, period
        self._seed = None
        self._step = 0

    @property
    def remaining(self) -> int | None:
        return None if self.length is None else self.length - 1 - self._step

    def reset(self, seed: int | None = None) -> Frame:
        self._seed, self._step = (0 if seed is None else seed), 0
        rng = np.random.default_rng(self._seed)
        n = self.n_cavs + 4
        self._start = rng.uniform(-30, 30, (n, 2))
        self._velocity = rng.uniform(-8, 8, (n, 2))
        self._classes = np.array([0] * (n - 2) + [1, 1])
        self._sizes = np.where(self._classes[:, None] == 0, [4.2, 1.9, 1.5], [0.6, 0.6, 1.7])
        return self._frame()

    def step(self) -> Frame:
        if self._seed is None or self.remaining == 0:
            raise RuntimeError("no frame to step to")
        self._step += 1
        return self._frame()

    def _frame(self) -> Frame:
        t = self._step * self.period
        xy = self._start + self._velocity * t
        yaw = np.arctan2(self._velocity[:, 1], self._velocity[:, 0])
        boxes = np.column_stack([xy, self._sizes[:, 2] / 2, self._sizes, yaw])
        rng = np.random.default_rng([self._seed, self._step])
        cavs = {}
        for i in range(self.n_cavs):
            points = rng.uniform(-40, 40, (self.points, 4)).astype(np.float32)
            points[:, 3] = rng.uniform(0, 1, self.points)
            cavs[f"cav{i}"] = CAV(f"cav{i}", pose_matrix(xy[i, 0], xy[i, 1], 1.8, yaw=yaw[i]), points,
                                  speed=float(np.hypot(*self._velocity[i])), object_id=100 + i)
        num_points = rng.integers(0, 30, (len(boxes), self.n_cavs))
        num_points[np.arange(self.n_cavs), np.arange(self.n_cavs)] = 0  # a LiDAR misses its own vehicle
        unseen = np.flatnonzero(num_points.sum(axis=1) == 0)
        num_points[unseen, (unseen + 1) % self.n_cavs] = 1  # everything is seen by some other CAV
        return Frame(t, cavs, Objects(boxes, self._classes, 100 + np.arange(len(boxes)), num_points))


def frames_of(seed, count, **kwargs):
    source = FakeSource(**kwargs)
    return [source.reset(seed)] + [source.step() for _ in range(count - 1)]


def files_of(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_exported_episodes_read_back_as_the_source_made_them(tmp_path):
    manifest = export(lambda: FakeSource(n_cavs=3), tmp_path, scenario="fake", episodes=2, frames=3, seed=5,
                      preset={"cavs": 3, "lidar": 16}, progress=False)
    dataset = OPV2V(tmp_path)
    assert dataset.episodes == ["fake_seed5", "fake_seed6"] and len(dataset) == 6
    for name, seed in (("fake_seed5", 5), ("fake_seed6", 6)):
        for k, original in enumerate(frames_of(seed, 3, n_cavs=3)):
            assert_frames_match(dataset.frame(name, k), original, atol=0.0)
    assert dataset.timestamps("fake_seed5") == ["000000", "000002", "000004"]  # 10 Hz: every second tick
    on_disk = json.loads((tmp_path / MANIFEST).read_text())
    assert on_disk == manifest
    assert [(e["seed"], e["frames"], e["complete"]) for e in manifest["episodes"]] == [(5, 3, True), (6, 3, True)]
    assert manifest["preset"] == {"cavs": 3, "lidar": 16} and manifest["scenario"] == "fake"
    assert {"python", "numpy", "pypcd4", "highway-env"} <= set(manifest["versions"])
    # Speeds come from the motion between frames: 3.6 x |velocity| in km/h.
    source = FakeSource(n_cavs=3)
    source.reset(5)
    content = yaml.safe_load((tmp_path / "fake_seed5" / "100" / "000002.yaml").read_text())
    for object_id, entry in {**content["vehicles"], **content["pedestrians"]}.items():
        assert entry["speed"] == pytest.approx(3.6 * np.hypot(*source._velocity[object_id - 100]))


def test_object_speeds_use_the_neighbouring_frames():
    before, frame, after = frames_of(1, 3)
    speeds = object_speeds(frame, before, after)
    expected = np.hypot(*(frame.objects.boxes[:, :2] - before.objects.boxes[:, :2]).T) / 0.1
    assert list(speeds) == frame.objects.ids.tolist()
    np.testing.assert_allclose(list(speeds.values()), expected)
    np.testing.assert_allclose(list(object_speeds(frame, None, after).values()), expected)
    assert object_speeds(frame, None, None) == {}


def test_an_episode_that_ends_early_is_recorded_as_it_is(tmp_path):
    manifest = export(lambda: FakeSource(length=2), tmp_path, scenario="short", episodes=1, frames=5, progress=False)
    assert manifest["episodes"][0]["frames"] == 2 and len(OPV2V(tmp_path)) == 2


def test_resume_after_an_interruption_gives_the_same_files(tmp_path, monkeypatch):
    import perception.datasets.opv2v as opv2v

    settings = dict(scenario="fake", episodes=2, frames=3, seed=2, progress=False)
    export(lambda: FakeSource(), tmp_path / "clean", **settings)

    real_write, calls = opv2v.atomic_write, []

    def interrupted(path, write):
        calls.append(path)
        if len(calls) == 7:  # the first episode's second frame, second CAV's cloud: mid-frame
            raise KeyboardInterrupt
        return real_write(path, write)

    monkeypatch.setattr(opv2v, "atomic_write", interrupted)
    with pytest.raises(KeyboardInterrupt):
        export(lambda: FakeSource(), tmp_path / "resumed", **settings)
    manifest = json.loads((tmp_path / "resumed" / MANIFEST).read_text())
    assert [e["complete"] for e in manifest["episodes"]] == [False, False]
    calls.clear()
    monkeypatch.setattr(opv2v, "atomic_write", lambda path, write: calls.append(path) or real_write(path, write))
    export(lambda: FakeSource(), tmp_path / "resumed", **settings)
    assert files_of(tmp_path / "resumed") == files_of(tmp_path / "clean")
    assert len(calls) == 2 * 3 * 2 * 2 - 4  # the complete first frame (two CAVs, pcd + yaml) is skipped
    calls.clear()
    export(lambda: FakeSource(), tmp_path / "resumed", **settings)
    assert calls == []  # finished episodes are not even replayed


KILLED_CHILD = """
import os, signal, sys
sys.path.insert(0, {root!r})
import perception.datasets.opv2v as opv2v
from coopenv.export import export
from tests.coopenv.test_export import FakeSource

real_write, calls = opv2v.atomic_write, []

def dying(path, write):
    calls.append(path)
    if len(calls) < 11:
        return real_write(path, write)
    def half_then_kill(handle):  # the 11th file (third frame, second CAV's cloud) is cut off by SIGKILL
        write(handle)
        handle.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    return real_write(path, half_then_kill)

opv2v.atomic_write = dying
export(lambda: FakeSource(), {out!r}, scenario="fake", episodes=1, frames=4, seed=9, progress=False)
"""


def test_a_killed_export_resumes_to_the_same_files(tmp_path):
    export(lambda: FakeSource(), tmp_path / "clean", scenario="fake", episodes=1, frames=4, seed=9, progress=False)
    out = tmp_path / "killed"
    child = subprocess.run([sys.executable, "-c", KILLED_CHILD.format(root=str(ROOT), out=str(out))],
                           capture_output=True, text=True, timeout=120)
    assert child.returncode == -9, child.stderr
    leftovers = [p.name for p in out.rglob(".*.tmp")]
    assert len(leftovers) == 1 and not (out / "fake_seed9" / "101" / "000004.pcd").exists()
    export(lambda: FakeSource(), out, scenario="fake", episodes=1, frames=4, seed=9, progress=False)
    assert files_of(out) == files_of(tmp_path / "clean")


def test_conflicting_settings_and_foreign_folders_are_refused(tmp_path):
    export(lambda: FakeSource(), tmp_path / "a", scenario="fake", episodes=1, frames=2, progress=False)
    with pytest.raises(ExportError, match="other settings.*frames_per_episode"):
        export(lambda: FakeSource(), tmp_path / "a", scenario="fake", episodes=1, frames=3, progress=False)
    more = export(lambda: FakeSource(), tmp_path / "a", scenario="fake", episodes=2, frames=2, progress=False)
    assert [e["name"] for e in more["episodes"]] == ["fake_seed0", "fake_seed1"]  # more episodes extend it
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "thesis.tex").write_text("precious")
    with pytest.raises(ExportError, match="not empty"):
        export(lambda: FakeSource(), tmp_path / "b", scenario="fake", episodes=1, frames=2, progress=False)
    for bad in (dict(episodes=0), dict(encoding="zip"), dict(scenario="../up")):
        arguments = dict(scenario="fake", episodes=1, frames=2, progress=False) | bad
        with pytest.raises(ExportError):
            export(lambda: FakeSource(), tmp_path / "c", **arguments)
    assert not os.path.exists(tmp_path / "c")


def test_export_command_end_to_end(tmp_path, capsys):
    import coopenv.sources.highway  # noqa: F401  (the live traffic source: a missing one fails, not skips)
    from coopenv.sources.replay import ReplaySource
    from policies.cli import main

    out = tmp_path / "out"
    arguments = ["export", "--scenario", "intersection", "--episodes", "1", "--frames", "2", "--out", str(out),
                 "--cavs", "2", "--lidar", "16", "--seed", "3"]
    assert main(arguments) == 0
    assert "2 frames" in capsys.readouterr().out
    source = ReplaySource(out)
    first = source.reset(0)
    assert source.kind == "export" and source.remaining == 1 and len(first.cavs) == 2
    assert all(len(cav.points) > 0 for cav in first.cavs.values())
    second = source.step()
    assert second.timestamp > first.timestamp
    before = files_of(out)
    assert main(arguments) == 0  # resuming a finished export changes nothing
    assert files_of(out) == before


class RefusingSource(FakeSource):
    """A source that refuses its settings when reset, as the live source does for more CAVs than its traffic."""

    def reset(self, seed=None):
        raise ValueError("n_cavs=50 but the traffic has 12 vehicles")


def test_settings_the_source_refuses_write_nothing(tmp_path):
    with pytest.raises(ExportError, match="cannot start episode fake_seed0 .*n_cavs=50"):
        export(RefusingSource, tmp_path / "out", scenario="fake", episodes=1, frames=2, progress=False)
    with pytest.raises(ExportError, match="seed must be an integer >= 0, got -5"):
        export(FakeSource, tmp_path / "out", scenario="fake", episodes=1, frames=2, seed=-5, progress=False)
    assert not (tmp_path / "out").exists()
    export(FakeSource, tmp_path / "out", scenario="fake", episodes=1, frames=2, progress=False)  # a fresh start
    assert len(OPV2V(tmp_path / "out")) == 2


@pytest.mark.parametrize("bad, message", [
    (["--seed", "-5"], "seed must be an integer >= 0, got -5"),
    (["--pedestrians", "-3"], "pedestrians must be an integer >= 0, got -3"),
    (["--frame-rate", "3"], "frame_rate must divide 20 .*got 3"),
    (["--scenario", "highway", "--pedestrians", "2"], "pedestrians must be 0 for 'highway'"),
], ids=["seed", "pedestrians", "frame-rate", "pedestrians-without-sidewalks"])
def test_export_command_checks_its_arguments_before_writing(tmp_path, bad, message):
    import coopenv.sources.highway  # noqa: F401  (the live traffic source: a missing one fails, not skips)
    from policies.cli import main

    with pytest.raises(SystemExit, match=f"coopenv export: {message}"):
        main(["export", "--frames", "2", "--out", str(tmp_path / "out"), "--cavs", "2", "--lidar", "16", *bad])
    assert not (tmp_path / "out").exists()


def test_export_command_refuses_more_cavs_than_traffic_and_the_corrected_rerun_works(tmp_path):
    import coopenv.sources.highway  # noqa: F401  (the live traffic source: a missing one fails, not skips)
    from policies.cli import main

    arguments = ["export", "--frames", "1", "--out", str(tmp_path / "out"), "--lidar", "16"]
    with pytest.raises(SystemExit, match="coopenv export: cannot start episode intersection_seed0 .*n_cavs=50"):
        main([*arguments, "--cavs", "50"])
    assert not (tmp_path / "out").exists()
    assert main([*arguments, "--cavs", "2"]) == 0
    assert len(OPV2V(tmp_path / "out")) == 1
