"""The channel as one stage (coopenv.channel): the environment asks its Conditions through their methods, so a
subclass changes what messages meet; the keywords reach the groups of coopenv.config by their field names."""

import inspect
from dataclasses import dataclass

import numpy as np
import pytest

import coopenv
from coopenv.comm import Link
from coopenv.conditions import PRESETS, Conditions
from coopenv.config import KEYWORDS, EnvConfig
from coopenv.lidar import LidarSimulator

FAST = {"detector": "oracle", "lidar": LidarSimulator(8, 256), "max_cycles": 4, "infos": "rich"}
ASK_ALL = np.array([1, 1, 1])


@dataclass(frozen=True)
class Deaf(Conditions):
    """Every message lost, through the method alone (no Loss model set)."""

    @property
    def ideal(self) -> bool:
        return False

    def lost(self, luck: np.ndarray, distance: np.ndarray) -> np.ndarray:
        return np.ones(np.shape(distance), dtype=bool)


@dataclass(frozen=True)
class Late(Conditions):
    """Every message 250 ms late, through the method alone (no Latency model set)."""

    @property
    def ideal(self) -> bool:
        return False

    def latency_ms(self, jitter: np.ndarray, payload_bytes: np.ndarray, link_rate: float) -> np.ndarray:
        return np.full(np.shape(payload_bytes), 250.0)


def test_a_conditions_subclass_that_loses_everything_is_obeyed():
    env = coopenv.parallel_env(**FAST, conditions=Deaf("deaf"), budget="dsrc-27")
    env.reset(seed=3)
    _, rewards, _, _, infos = env.step({a: ASK_ALL for a in env.agents})
    for agent, info in infos.items():
        assert info["served"] and sorted(info["lost"]) == sorted(info["served"])
        assert info["quality"] == info["quality_ego"] and rewards[agent] == 0.0


def test_a_conditions_subclass_with_its_own_latency_delivers_old_data():
    env = coopenv.parallel_env(**FAST, conditions=Late("late"), budget="dsrc-27")
    env.reset(seed=3)
    for _ in range(3):
        _, _, _, _, infos = env.step({a: ASK_ALL for a in env.agents})
    assert all(set(info["latency_ms"].values()) == {250.0} for info in infos.values())
    view = env._now()
    served = env.channel.serve(view, env._requests(view, {a: ASK_ALL for a in env.agents}),
                               [view.index[a] for a in env.agents])
    deliveries = [d for got in served.deliveries.values() for d in got.values()]
    assert deliveries and all(d.state is not view.state for d in deliveries)  # captured frames before


def test_the_link_keeps_the_presets_rate_and_its_bytes_per_frame():
    assert Link.of("cv2x-7.2") == Link(90_000, 7_200_000.0)
    assert Link.of("dsrc-27") == Link(337_500, 27_000_000.0)
    assert Link.of(12_345) == Link(12_345, 12_345 * 80.0)
    env = coopenv.parallel_env(**FAST, budget="dsrc-3.6")
    assert env.budget == 45_000 and env.channel.link.rate == 3_600_000.0


def test_every_keyword_is_spelled_once_and_routed_to_its_group():
    signature = inspect.signature(coopenv.CoopPerceptionEnv)
    assert list(signature.parameters) == list(KEYWORDS)
    assert signature.parameters["budget"].default == "cv2x-7.2"
    config = EnvConfig.from_keywords(budget="dsrc-27", quality="recall", cache=2, n_cavs=3, drop_penalty=0.5,
                                     conditions="ideal", render_mode="rgb_array")
    assert config.channel.budget == 337_500 and config.scoring.quality == "recall" and config.memory.cache == 2
    assert config.scene.n_cavs == 3 and config.reward.drop_penalty == 0.5
    assert config.channel.conditions is PRESETS["ideal"] and config.render_mode == "rgb_array"
    with pytest.raises(TypeError, match="unknown keyword 'budgett'.*budget"):
        coopenv.parallel_env(budgett=5)


def test_source_options_reach_the_source_and_unknown_ones_are_refused():
    env = coopenv.parallel_env(**FAST, scenario="highway", source_options={"substeps": 2})
    assert env._make_source().substeps == 2
    with pytest.raises(ValueError, match=r"source_options \['wind'\] are not options of live traffic"):
        coopenv.parallel_env(**FAST, source_options={"wind": 3})
    with pytest.raises(ValueError, match="source_options must be a dict"):
        coopenv.parallel_env(**FAST, source_options=[1])
