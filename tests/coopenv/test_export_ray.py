"""``coopenv export --ray``: episodes as Ray tasks write the files of a serial export, resume like it, and a failed
task leaves a folder the next run completes. One Ray session for the module (starting Ray takes seconds)."""

import json
import sys

import pytest

from coopenv.cluster import RayMissing, ray_session
from coopenv.export import ExportError, export
from perception.datasets.recordings import MANIFEST
from tests.coopenv.test_export import FakeSource, files_of

SETTINGS = dict(scenario="fake", episodes=3, frames=3, seed=4, progress=False)


@pytest.fixture(scope="module")
def ray():
    with ray_session(None) as ray:
        yield ray


class FailingOnSeed(FakeSource):
    """A source whose traffic cannot be built for one seed (as the live source fails for some settings)."""

    def __init__(self, bad: int):
        super().__init__()
        self.bad = bad

    def reset(self, seed=None):
        if seed == self.bad:
            raise ValueError(f"no traffic for seed {seed}")
        return super().reset(seed)


def inodes(folder):
    return {str(p.relative_to(folder)): p.stat().st_ino for p in folder.rglob("*") if p.is_file()}


def test_ray_tasks_write_the_files_of_a_serial_export(tmp_path, ray):
    export(FakeSource, tmp_path / "serial", **SETTINGS)
    manifest = export(FakeSource, tmp_path / "ray", **SETTINGS, ray=True)
    assert [e["complete"] for e in manifest["episodes"]] == [True] * 3
    assert files_of(tmp_path / "ray") == files_of(tmp_path / "serial")  # the manifest too


def test_a_ray_export_resumes_what_a_serial_one_left(tmp_path, monkeypatch, ray):
    import perception.datasets.opv2v as opv2v

    export(FakeSource, tmp_path / "clean", **SETTINGS)
    real_write, calls = opv2v.atomic_write, []

    def interrupted(path, write):
        calls.append(path)
        if len(calls) == 12 + 6:  # episode 0 whole (3 frames x 2 CAVs x pcd + yaml), then mid-frame 1 of episode 1
            raise KeyboardInterrupt
        return real_write(path, write)

    out = tmp_path / "resumed"
    monkeypatch.setattr(opv2v, "atomic_write", interrupted)
    with pytest.raises(KeyboardInterrupt):
        export(FakeSource, out, **SETTINGS)
    monkeypatch.undo()
    (out / "fake_seed5" / "101" / ".000002.pcd.999-dead.tmp").write_bytes(b"half a cloud")  # a killed write
    before = inodes(out)
    export(FakeSource, out, **SETTINGS, ray=True)
    assert files_of(out) == files_of(tmp_path / "clean")
    after = inodes(out)
    complete = ("fake_seed4", "fake_seed5/100/000000", "fake_seed5/101/000000")  # episode 4, frame 0 of episode 5
    kept = [name for name in before if name.startswith(complete)]
    assert len(kept) == 12 + 4 and all(after[name] == before[name] for name in kept)  # complete work is not redone


def test_a_failed_task_leaves_the_other_episodes_recorded_and_the_rerun_completes(tmp_path, ray):
    export(FakeSource, tmp_path / "clean", **SETTINGS)
    out = tmp_path / "out"
    with pytest.raises(ExportError, match="cannot start episode fake_seed5 .*no traffic for seed 5"):
        export(lambda: FailingOnSeed(bad=5), out, **SETTINGS, ray=True)
    manifest = json.loads((out / MANIFEST).read_text())
    assert [(e["name"], e["complete"]) for e in manifest["episodes"]] == [
        ("fake_seed4", True), ("fake_seed5", False), ("fake_seed6", True)]
    assert not list(out.rglob("*.tmp"))
    export(FakeSource, out, **SETTINGS, ray=True)
    assert files_of(out) == files_of(tmp_path / "clean")


def test_ray_arguments_are_checked_before_anything_is_written(tmp_path, monkeypatch, capsys):
    from policies.cli import main

    with pytest.raises(ExportError, match="address 'head:6379' is the Ray cluster of ray=True"):
        export(FakeSource, tmp_path / "out", **SETTINGS, address="head:6379")
    with pytest.raises(SystemExit):
        main(["export", "--out", str(tmp_path / "out"), "--address", "head:6379"])
    assert "--address is the Ray cluster to run on: it needs --ray" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)  # Ray not installed
    with pytest.raises(RayMissing, match=r"needs ray: pip install 'coopenv\[ray\]'"):
        export(FakeSource, tmp_path / "out", **SETTINGS, ray=True)
    with pytest.raises(SystemExit, match=r"coopenv coop-synth: .*pip install 'coopenv\[ray\]'"):
        main(["coop-synth", "--out", str(tmp_path / "out"), "--ray"])
    assert not (tmp_path / "out").exists()


def test_coop_synth_ray_exports_every_part_as_ray_tasks(tmp_path, monkeypatch, ray):
    import coopenv.export
    from coopenv.coop_synth import SPLITS
    from policies.cli import main

    calls = []
    monkeypatch.setattr(coopenv.export, "export_scenes", lambda **kwargs: calls.append(kwargs))
    assert main(["coop-synth", "--out", str(tmp_path), "--splits", "validate", "--ray"]) == 0
    assert calls == [{**part.export_arguments(tmp_path / "validate"), "ray": True} for part in SPLITS["validate"]]
