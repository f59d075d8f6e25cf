"""Settings and step inputs refused at construction (or at the step that gets them) with an error naming them."""

import numpy as np
import pytest

import coopenv
from coopenv.config import MAX_BEV_SIZE, MAX_CACHED_FRAMES
from coopenv.episode_cache import EpisodeCache
from coopenv.lidar import LidarSimulator
from coopenv.rewards import Reward

FAST = {"detector": "oracle", "lidar": LidarSimulator(8, 256), "max_cycles": 12}


class Broken(Reward):
    """A reward that gives ``rewards`` and ``terms`` made by ``make(n)`` for ``n`` live agents."""

    def __init__(self, make):
        super().__init__()
        self.make = make

    def __call__(self, outcome):
        return self.make(len(outcome.quality))


@pytest.mark.parametrize("make, message", [
    (lambda n: (np.full(n, np.nan), {"gain": np.zeros(n)}), "rewards .*NaN or infinite"),
    (lambda n: (np.zeros(n), {"gain": np.zeros(n), "bonus": np.full(n, np.inf)}), "term 'bonus' .*NaN or infinite"),
    (lambda n: (np.zeros(n + 1), {"gain": np.zeros(n + 1)}), r"rewards of shape \(5,\).*4 live agents"),
    (lambda n: (np.zeros(n - 1), {"gain": np.zeros(n - 1)}), r"rewards of shape \(3,\)"),
    (lambda n: (np.zeros(n), {"gain": np.zeros(n - 1)}), r"term 'gain' of shape \(3,\)"),
    (lambda n: (np.zeros(n), [np.zeros(n)]), "terms as a dict"),
    (lambda n: (np.array(["1"] * n), {}), "numbers"),
    (lambda n: np.zeros(n), "rewards, terms"),
])
def test_a_reward_that_is_not_finite_or_of_the_wrong_shape_is_refused_naming_its_class(make, message):
    env = coopenv.parallel_env(**FAST, reward=Broken(make))
    env.reset(seed=0)
    actions = {a: np.zeros(env.partners, dtype=np.int64) for a in env.agents}
    for call in (env.preview, env.step):
        with pytest.raises(ValueError, match=f"Broken.*{message}"):
            call(actions)


def test_the_default_and_a_subclassed_reward_still_pass_the_check():
    class Bonus(Reward):
        def terms(self, outcome):
            return {**super().terms(outcome), "bonus": np.full(len(outcome.quality), 0.25)}

    for reward in (Reward(cost_weight=1.0, team=True), Bonus()):
        env = coopenv.parallel_env(**FAST, reward=reward)
        env.reset(seed=0)
        _, rewards, _, _, infos = env.step({a: np.full(env.partners, 5) for a in env.agents})
        assert all(np.isfinite(list(rewards.values())))
        assert all(sum(v for k, v in i.items() if k.startswith("reward_")) == pytest.approx(rewards[a])
                   for a, i in infos.items())


def test_the_bev_raster_is_bounded():
    assert MAX_BEV_SIZE == 1024
    env = coopenv.parallel_env(**FAST, observation="dict", bev_size=MAX_BEV_SIZE)
    assert env.observation_space("cav0")["bev"].shape == (3, 1024, 1024)
    for bad in (MAX_BEV_SIZE + 1, 20_000):
        with pytest.raises(ValueError, match="bev_size must be an integer from 1 to 1024"):
            coopenv.parallel_env(**FAST, observation="dict", bev_size=bad)
    for bad in (0, 32.0, "32", True):
        with pytest.raises(ValueError, match="bev_size must be an integer"):
            coopenv.parallel_env(**FAST, observation="dict", bev_size=bad)


def test_a_cache_of_live_traffic_bounds_the_episode_length_at_construction():
    assert MAX_CACHED_FRAMES == 10_000
    for cache in (1, EpisodeCache(1)):
        with pytest.raises(ValueError, match="max_cycles .*10,000.*cache"):
            coopenv.parallel_env(**{**FAST, "max_cycles": 10 ** 12}, cache=cache)
        with pytest.raises(ValueError, match="max_cycles"):
            coopenv.parallel_env(**{**FAST, "max_cycles": MAX_CACHED_FRAMES + 1}, cache=cache)
    coopenv.parallel_env(**{**FAST, "max_cycles": MAX_CACHED_FRAMES}, cache=1)
    coopenv.parallel_env(**{**FAST, "max_cycles": 10 ** 12})  # no cache: nothing is pre-rolled
    coopenv.parallel_env(**{**FAST, "max_cycles": 10 ** 12}, cache=0)


@pytest.mark.parametrize("kwargs, message", [
    ({"pose_noise": "12"}, "pose_noise"), ({"pose_noise": (True, 0.0)}, "pose_noise"),
    ({"pose_noise": ("0.2", "0.2")}, "pose_noise"), ({"pose_noise": (0.2, 0.2, 0.2)}, "pose_noise"),
    ({"episode_seeds": True}, "episode_seeds"), ({"episode_seeds": 10 ** 30}, "episode_seeds"),
    ({"episode_seeds": 2 ** 31 + 1}, "episode_seeds"),
    ({"iou_threshold": "0.5"}, "iou_threshold"), ({"iou_threshold": True}, "iou_threshold"),
    ({"iou_threshold": 0.0}, "iou_threshold"), ({"iou_threshold": float("nan")}, "iou_threshold"),
    ({"score_threshold": "0.5"}, "score_threshold"), ({"score_threshold": False}, "score_threshold"),
    ({"score_threshold": 1.0}, "score_threshold"),
    ({"budget": 1e300}, "budget"), ({"budget": 2 ** 70}, "budget"), ({"budget": 10 ** 9 + 1}, "budget"),
    ({"budget": float("inf")}, "budget"), ({"budget": "90000"}, "budget"),
    ({"bytes_per_value": float("nan")}, "bytes_per_value"), ({"bytes_per_value": 10 ** 20}, "bytes_per_value"),
    ({"bytes_per_value": 9}, "bytes_per_value"), ({"bytes_per_value": 2.0}, "bytes_per_value"),
    ({"levels": ("0.1", "0.2")}, "levels"), ({"levels": (True,)}, "levels"), ({"levels": "0.5"}, "levels"),
    ({"communication_range": "70"}, "communication_range"), ({"communication_range": True}, "communication_range"),
    ({"cost_weight": "0"}, "cost_weight"), ({"drop_penalty": True}, "drop_penalty"),
    ({"cost_weight": "0", "reward": Reward()}, "cost_weight"),
    ({"team_reward": "yes", "reward": Reward()}, "team_reward"),
    ({"box_compensation": "yes"}, "box_compensation"), ({"late_merge": "nms"}, "late_merge"),
    ({"map_compensation": "flow"}, "map_compensation"),
])
def test_numbers_are_not_strings_or_bools_and_are_bounded_at_construction(kwargs, message):
    with pytest.raises(ValueError, match=message):
        coopenv.parallel_env(**FAST, **kwargs)


def test_the_bounds_themselves_and_numpy_numbers_are_accepted():
    env = coopenv.parallel_env(**{**FAST, "max_cycles": 3}, budget=10 ** 9, episode_seeds=2 ** 31, bytes_per_value=8,
                               iou_threshold=1.0, score_threshold=0.0, pose_noise=np.array([0.1, 0.2]),
                               levels=np.array([0.01, 0.1]), cache=1)
    assert env.budget == 10 ** 9 and env.config.channel.conditions.pose_noise == (0.1, 0.2)
    assert env.levels.sparse == (0.01, 0.1)
    env.reset()
    assert 0 <= env._seed < 2 ** 31
    assert coopenv.parallel_env(**FAST, budget=np.float64(5e4), pose_noise=[0, 1]).budget == 50_000


def test_actions_must_be_a_dict_keyed_by_the_scenes_agents():
    env = coopenv.parallel_env(**FAST)
    env.reset(seed=0)
    good = {a: np.zeros(env.partners, dtype=np.int64) for a in env.agents}
    for call in (env.step, env.preview):
        for bad in (None, [good[a] for a in env.agents], np.zeros((4, 3))):
            with pytest.raises(ValueError, match="actions must be a dict of the live agents' actions"):
                call(bad)
        with pytest.raises(ValueError, match=r"no agent of this scene: 'bogus', 'cav9'"):
            call({**good, "bogus": good["cav0"], "cav9": good["cav0"]})
    env.step(good)  # nothing above advanced the episode
    assert env._t == 1


def test_the_aec_view_still_steps_through_whole_episodes():
    aec = coopenv.env(**{**FAST, "max_cycles": 3})
    aec.reset(seed=0)
    steps = 0
    for _ in aec.agent_iter():
        _, _, termination, truncation, _ = aec.last()
        aec.step(None if termination or truncation else np.zeros(3, dtype=np.int64))
        steps += 1
    assert steps == 3 * 4 + 4



@pytest.mark.parametrize("keyword", ["cost_weight", "communication_range", "iou_threshold"])
def test_integers_past_int64_are_numbers_and_past_float_refused_naming_the_keyword(keyword):
    with pytest.raises(ValueError, match=keyword):
        coopenv.parallel_env(detector="oracle", **{keyword: 10 ** 400})
    if keyword != "iou_threshold":  # at most 1
        assert coopenv.parallel_env(detector="oracle", **{keyword: 2 ** 70}).config is not None
