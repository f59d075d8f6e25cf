import json

import numpy as np
import pytest

from coopenv.export import export
from coopenv.sources import FrameSource
from coopenv.sources.replay import ReplaySource
from perception.datasets.common import DatasetError
from perception.datasets.opv2v import OPV2V, write_frame
from perception.datasets.recordings import MANIFEST
from tests.coopenv.test_export import FakeSource, frames_of
from tests.perception.test_codd import FRAMES, write_snippet
from tests.perception.test_opv2v import assert_frames_match


@pytest.fixture
def recording(tmp_path):
    """Two OPV2V scenarios of 4 and 3 frames from the fake traffic."""
    for name, seed, count in (("town_a", 1, 4), ("town_b", 2, 3)):
        for frame in frames_of(seed, count):
            write_frame(frame, tmp_path / name)
    return tmp_path


def test_serves_episodes_in_order_with_the_protocol(recording):
    source = ReplaySource(recording, episode="town_b")
    assert isinstance(source, FrameSource) and source.kind == "opv2v"
    assert source.episodes == ["town_a", "town_b"] and source.remaining == 0
    with pytest.raises(RuntimeError, match="before reset"):
        source.step()
    originals = frames_of(2, 3)
    assert_frames_match(source.reset(), originals[0])
    assert source.remaining == 2
    assert_frames_match(source.step(), originals[1])
    assert_frames_match(source.step(), originals[2])
    assert source.remaining == 0
    with pytest.raises(RuntimeError, match="no frame after"):
        source.step()
    assert source.reset(episode=0).timestamp == 0.0 and source.episode == "town_a" and source.remaining == 3


def drawn_episodes(source, seeds):
    names = []
    for seed in seeds:
        source.reset(seed)
        names.append(source.episode)
    return names


def test_reset_draws_episodes_reproducibly(recording):
    source = ReplaySource(recording)
    drawn = drawn_episodes(source, range(12))
    assert set(drawn) == {"town_a", "town_b"}
    assert drawn_episodes(ReplaySource(recording), range(12)) == drawn
    unseeded = [None] * 6  # without a seed, each reset draws from the generator seeded at construction
    assert drawn_episodes(ReplaySource(recording, seed=7), unseeded) == drawn_episodes(ReplaySource(recording, seed=7),
                                                                                      unseeded)
    with pytest.raises(ValueError, match="no episode"):
        source.reset(episode="town_z")
    with pytest.raises(ValueError, match="out of range"):
        ReplaySource(recording, episode=2)


def test_a_cav_that_leaves_stays_gone(recording):
    folder = recording / "town_a" / "101"  # cav1's folder: it misses frame 1 but is back in frames 2 and 3
    for suffix in (".pcd", ".yaml"):
        (folder / f"000002{suffix}").unlink()
    source = ReplaySource(recording, episode="town_a")
    assert sorted(source.reset().cavs) == ["cav0", "cav1"]
    assert sorted(source.step().cavs) == ["cav0"]
    later = source.step()
    assert sorted(later.cavs) == ["cav0"]
    full = OPV2V(recording).frame("town_a", 2)
    assert sorted(full.cavs) == ["cav0", "cav1"]
    np.testing.assert_array_equal(later.objects.num_points, full.objects.num_points[:, [0]])
    np.testing.assert_array_equal(later.objects.ids, full.objects.ids)


def test_codd_snippets_and_exports_are_recognised(tmp_path):
    snippet = write_snippet(tmp_path / "m1v3p2s0.hdf5")
    source = ReplaySource(snippet)
    assert source.kind == "codd" and source.episodes == ["m1v3p2s0"]
    source.reset()
    assert source.remaining == FRAMES - 1 and sorted(source.step().cavs) == ["0", "1"]
    export(lambda: FakeSource(), tmp_path / "export", scenario="fake", episodes=2, frames=2, progress=False)
    source = ReplaySource(tmp_path / "export", episode=1)
    assert source.kind == "export" and source.episodes == ["fake_seed0", "fake_seed1"]
    assert_frames_match(source.reset(), frames_of(1, 1)[0])


def test_exports_serve_only_complete_episodes_and_check_their_manifest(tmp_path):
    """The recording reader's checks (tests/perception/test_recordings.py) reach the source."""
    out = tmp_path / "split" / "export"
    export(lambda: FakeSource(), out, scenario="fake", episodes=2, frames=2, progress=False)
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["episodes"][0]["complete"] = False
    (out / MANIFEST).write_text(json.dumps(manifest))
    assert ReplaySource(out).episodes == ["fake_seed1"]
    source = ReplaySource(tmp_path / "split")  # a folder of exports (a coop-synth split)
    assert source.kind == "exports" and source.episodes == ["export/fake_seed1"]
    assert_frames_match(source.reset(), frames_of(1, 1)[0])
    manifest["episodes"][1]["name"] = "../fake_seed1"
    (out / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="plain folder name"):
        ReplaySource(out)
    with pytest.raises(FileNotFoundError, match="no recording"):
        ReplaySource(tmp_path / "missing")
