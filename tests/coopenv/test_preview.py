"""``CoopPerceptionEnv.preview``: the rewards a step would give, with no side effect on the episode."""

import numpy as np
import pytest

import coopenv
from coopenv.lidar import LidarSimulator
from tests.coopenv.test_memo import identical

SCENE = {"detector": "oracle", "lidar": LidarSimulator(8, 256), "max_cycles": 5, "conditions": "v2x-vit"}


def random_actions(env, rng) -> dict:
    return {a: rng.integers(0, env.levels.count, env.partners) for a in env.agents}


def run(env, previews: int, seeds=(0, 1)) -> list:
    """Every reset's and step's output over the seeds' episodes under random requests, with ``previews`` random
    previews before each step (and one of the step's own actions, checked against the step's rewards)."""
    record, rng, other = [], np.random.default_rng(3), np.random.default_rng(4)
    for seed in seeds:
        record.append(env.reset(seed=seed))
        while env.agents:
            for _ in range(previews):
                env.preview(random_actions(env, other))
            actions = random_actions(env, rng)
            expected = env.preview(actions) if previews else None
            record.append(env.step(actions))
            if expected is not None:
                assert expected == record[-1][1]
    return record


@pytest.mark.parametrize("cache", [0, 1])
@pytest.mark.parametrize("shared_channel", [False, True])
def test_preview_gives_the_steps_rewards_and_changes_nothing(shared_channel, cache):
    config = {**SCENE, "shared_channel": shared_channel, "cache": cache}
    plain, previewed = coopenv.parallel_env(**config), coopenv.parallel_env(**config)
    identical(run(plain, previews=0), run(previewed, previews=3), f"shared_channel={shared_channel}")
    if cache:
        assert previewed.fusion_memo.hits > 0  # the step's fusion was the preview's
    with pytest.raises(RuntimeError, match="episode is over"):
        previewed.preview({})


@pytest.mark.parametrize("config, independent", [({"shared_channel": False}, True), ({}, False),
                                                 ({"shared_channel": False, "team_reward": True}, False)])
def test_independent_rewards_hold_where_the_env_says_so(config, independent):
    """With a budget per receiver and no team reward, what the others ask never changes an agent's reward."""
    env = coopenv.parallel_env(**SCENE, budget=30_000, **config)
    assert env.independent_rewards is independent
    env.reset(seed=1)  # all four in range of each other: one medium
    env.step({a: np.zeros(env.partners, np.int64) for a in env.agents})  # the first frame's data are its own
    rng = np.random.default_rng(0)
    last = env.agents[-1]  # served after the others' requests of equal cost
    mine = np.full(env.partners, 3)  # 2 % of every partner's map with its flow: more than a shared 30 kB a frame takes
    seen = {env.preview({**random_actions(env, rng), last: mine})[last] for _ in range(12)}
    assert (len(seen) == 1) is independent
