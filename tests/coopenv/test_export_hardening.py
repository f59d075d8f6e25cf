"""What ``coopenv export`` and ``coopenv coop-synth`` refuse before writing anything: an output holding a link (a
resumed export would write through it, outside ``--out``), an ``--out`` that is a file or an unrelated folder, and
a Ray address nothing answers at (``ray.init`` would wait minutes). No Ray cluster is started here: the address
tests run in a thread with a timeout, against loopback ports nothing listens on (and "foo:bar")."""

import json
import socket

import pytest

from coopenv.export import ExportError, export
from perception.datasets.recordings import MANIFEST
from tests.coopenv.test_export import FakeSource, files_of
from tests.waiting import raised_within

WAIT = 20.0  # seconds: ray.init waits for minutes on an address nobody answers at

SETTINGS = dict(scenario="fake", episodes=1, frames=3, seed=0, progress=False)


def unfinished_export(out):
    """An export of one episode whose last frame is missing and whose manifest marks it unfinished."""
    export(FakeSource, out, **SETTINGS)
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["episodes"][0].update(frames=2, complete=False)
    (out / MANIFEST).write_text(json.dumps(manifest))
    for path in (out / "fake_seed0").rglob("000004.*"):
        path.unlink()
    return out


def test_a_resumed_export_refuses_a_linked_cav_folder(tmp_path):
    out = unfinished_export(tmp_path / "out")
    elsewhere = tmp_path / "elsewhere"
    (out / "fake_seed0" / "100").rename(elsewhere)
    (out / "fake_seed0" / "100").symlink_to(elsewhere, target_is_directory=True)
    before, manifest = files_of(elsewhere), (out / MANIFEST).read_bytes()
    with pytest.raises(ExportError, match="is a symbolic link") as error:
        export(FakeSource, out, **SETTINGS)
    assert str(out / "fake_seed0" / "100") in str(error.value)
    assert files_of(elsewhere) == before and (out / MANIFEST).read_bytes() == manifest  # nothing written


def test_a_resumed_export_refuses_linked_files_even_inside_the_output(tmp_path):
    out = unfinished_export(tmp_path / "out")
    target = out / "fake_seed0" / "101" / "000000.yaml"
    link = out / "fake_seed0" / "101" / "000004.yaml"
    link.symlink_to(target)
    with pytest.raises(ExportError, match="is a symbolic link") as error:
        export(FakeSource, out, **SETTINGS)
    assert str(link) in str(error.value)


def test_export_and_coop_synth_refuse_a_file_as_out(tmp_path, monkeypatch):
    import coopenv.export
    from policies.cli import main

    file = tmp_path / "notes.txt"
    file.write_text("precious")
    with pytest.raises(ExportError, match="not a folder") as error:
        export(FakeSource, file, **SETTINGS)
    assert str(file) in str(error.value)
    with pytest.raises(SystemExit, match=f"coopenv export: .*{file}.* not a folder"):
        main(["export", "--frames", "1", "--out", str(file), "--cavs", "2", "--lidar", "16"])
    calls = []
    monkeypatch.setattr(coopenv.export, "export_scenes", lambda **kwargs: calls.append(kwargs))
    with pytest.raises(SystemExit, match=f"coopenv coop-synth: .*{file}.* not a folder"):
        main(["coop-synth", "--out", str(file), "--splits", "validate"])
    assert calls == [] and file.read_text() == "precious"


def test_coop_synth_refuses_an_unrelated_folder_and_resumes_its_own(tmp_path, monkeypatch):
    import coopenv.export
    from coopenv.coop_synth import SPLITS
    from policies.cli import main

    calls = []
    monkeypatch.setattr(coopenv.export, "export_scenes", lambda **kwargs: calls.append(kwargs))
    (tmp_path / "thesis").mkdir()
    (tmp_path / "thesis" / "thesis.tex").write_text("precious")
    with pytest.raises(SystemExit, match=f"coopenv coop-synth: {tmp_path / 'thesis'} is not empty"):
        main(["coop-synth", "--out", str(tmp_path / "thesis"), "--splits", "validate"])
    assert calls == []
    bench = tmp_path / "bench"
    export(FakeSource, bench / "validate" / "intersection", **SETTINGS)  # a benchmark begun earlier
    assert main(["coop-synth", "--out", str(bench), "--splits", "validate"]) == 0
    assert calls == [part.export_arguments(bench / "validate") for part in SPLITS["validate"]]
    (bench / "validate" / "stray").mkdir()
    with pytest.raises(SystemExit, match="coopenv coop-synth: .*stray"):
        main(["coop-synth", "--out", str(bench), "--splits", "validate"])


def unused_port() -> int:
    """A loopback port nothing listens on (bound, then released)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]



@pytest.mark.parametrize("address", ["127.0.0.1:{port}", "ray://127.0.0.1:{port}", "foo:bar", "127.0.0.1"],
                         ids=["nothing-listens", "client-nothing-listens", "not-host-port", "no-port"])
def test_a_ray_address_nothing_answers_at_is_refused_quickly_before_writing(tmp_path, address):
    pytest.importorskip("ray")
    address, out = address.format(port=unused_port()), tmp_path / "out"
    error = raised_within(lambda: export(FakeSource, out, **SETTINGS, ray=True, address=address), WAIT)
    assert isinstance(error, ExportError) and repr(address) in str(error), error
    assert not out.exists()


def test_the_command_lines_refuse_a_bad_ray_address_in_one_line(tmp_path):
    pytest.importorskip("ray")
    from policies.cli import main

    commands = (["export", "--frames", "1", "--cavs", "2", "--lidar", "16"], ["coop-synth", "--splits", "validate"])
    for command in commands:
        out, address = tmp_path / command[0], f"127.0.0.1:{unused_port()}"
        error = raised_within(lambda: main([*command, "--out", str(out), "--ray", "--address", address]), WAIT)  # noqa: B023
        assert isinstance(error, SystemExit), error  # a one-line message on stderr, exit status 1
        assert str(error.code).startswith(f"coopenv {command[0]}: no Ray cluster answers at address {address!r}")
        assert "\n" not in str(error.code) and not out.exists()
