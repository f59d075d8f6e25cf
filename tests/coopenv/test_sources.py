"""The source registry: which kind of source serves a scene, and adding a kind without touching the env."""

import subprocess
import sys

import pytest

from coopenv.export import export
from coopenv.lidar import LidarSimulator
from coopenv.sources.base import EpisodicSource, FrameSource
from coopenv.sources.highway import HighwaySource
from coopenv.sources.registry import open_source, register_source, source_kinds, unregister_source
from coopenv.sources.replay import ReplaySource
from tests.coopenv.test_export import FakeSource


@pytest.fixture
def fake_kind():
    """A third kind of source, registered the way a new module of coopenv.sources would register itself."""

    @register_source("fake-test", claims=lambda request: request.data_dir is None and request.scenario == "fake-town")
    def open_fake(request):
        return (lambda: FakeSource(n_cavs=request.n_cavs, length=request.max_cycles)), \
            [f"cav{k}" for k in range(request.n_cavs)]

    yield open_fake
    unregister_source("fake-test")


def test_a_registered_kind_is_chosen_for_the_scenes_it_claims(fake_kind, tmp_path):
    assert list(source_kinds())[0] == "fake-test"      # the default priority is asked before the fallbacks
    factory, agents = open_source(scenario="fake-town", n_cavs=3, max_cycles=5)
    source = factory()
    assert isinstance(source, FakeSource) and isinstance(source, FrameSource) and source is not factory()
    assert agents == ["cav0", "cav1", "cav2"] and list(source.reset(0).cavs) == agents and source.remaining == 4
    # Scenes it does not claim still go to the built-in kinds.
    factory, agents = open_source(scenario="roundabout", n_cavs=2, lidar=LidarSimulator(4, 64), max_cycles=3)
    assert isinstance(factory(), HighwaySource) and agents == ["cav0", "cav1"]
    export(lambda: FakeSource(n_cavs=2), tmp_path, scenario="fake", episodes=1, frames=2, progress=False)
    factory, agents = open_source(scenario="fake-town", data_dir=tmp_path)
    assert isinstance(factory(), ReplaySource) and agents == ["cav0", "cav1"]


def test_live_or_replay_by_data_dir(tmp_path):
    assert {"highway", "replay"} <= set(source_kinds())
    factory, agents = open_source(scenario="highway", n_cavs=3, lidar="16", max_cycles=7)
    source = factory()
    assert isinstance(source, HighwaySource) and not isinstance(source, EpisodicSource)
    assert (source.scenario, source.n_cavs, source.episode_frames, source.lidar.channels) == ("highway", 3, 7, 16)
    assert agents == ["cav0", "cav1", "cav2"]
    with pytest.raises(ValueError, match="n_cavs must be an integer >= 2, got 1"):
        open_source(n_cavs=1)
    factory, _ = open_source(scenario="parking", n_cavs=2)
    with pytest.raises(ValueError, match="scenario must be one of"):      # checked when a source is built
        factory()
    # A recording: its agents are the CAVs of all its episodes; every factory call is a fresh source.
    export(lambda: FakeSource(n_cavs=2), tmp_path, scenario="fake", episodes=2, frames=2, progress=False)
    factory, agents = open_source(n_cavs=1, data_dir=tmp_path)
    source = factory()
    assert isinstance(source, ReplaySource) and isinstance(source, EpisodicSource) and source is not factory()
    assert agents == ["cav0", "cav1"] and source.episodes == ["fake_seed0", "fake_seed1"]


def test_conflicting_registrations_are_refused(fake_kind):
    with pytest.raises(ValueError, match="already registered"):
        register_source("fake-test", claims=lambda request: True)(lambda request: None)

    @register_source("fake-rival", claims=lambda request: request.scenario == "fake-town")
    def open_rival(request):
        raise AssertionError("not to be opened")

    try:
        with pytest.raises(ValueError, match="all claim"):
            open_source(scenario="fake-town")
    finally:
        unregister_source("fake-rival")
    with pytest.raises(KeyError, match="no source kind"):
        unregister_source("fake-rival")
    with pytest.raises(ValueError, match="priority"):
        register_source("fake-bad", claims=lambda request: True, priority=1.5)


def test_every_module_of_the_package_registers_itself_unasked():
    code = ("from coopenv.sources.registry import source_kinds; import sys; "
            "assert 'coopenv.sources.highway' not in sys.modules; print(sorted(source_kinds()))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert result.stdout.strip() == "['highway', 'replay']"
