import numpy as np
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test, render_test, seed_test

import coopenv
from coopenv.export import export
from coopenv.lidar import LidarSimulator
from coopenv.observation import EGO, SLOT, slot_features
from coopenv.render import _VEHICLE_COLOURS as VEHICLE_COLOURS
from coopenv.render import LINK_COLOURS
from coopenv.sources.highway import HighwaySource

SCENE = {"lidar": LidarSimulator(8, 256), "max_cycles": 12}  # a small LiDAR and short episodes
FAST = {"detector": "oracle", **SCENE}


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay")

    def make_source():
        return HighwaySource("intersection", n_cavs=3, seed=0, lidar=LidarSimulator(8, 256), episode_frames=6)

    export(make_source, out, scenario="intersection", episodes=2, frames=6, seed=0, progress=False)
    return out


def replay_config(recording) -> dict:
    return {"detector": "oracle", "data_dir": str(recording), "max_cycles": 12}


@pytest.fixture(params=["default", "replay"])
def config(request, recording):
    return dict(FAST) if request.param == "default" else replay_config(recording)


def test_parallel_api(config):
    parallel_api_test(coopenv.parallel_env(**config), num_cycles=30)


def test_aec_api(config):
    api_test(coopenv.env(**config), num_cycles=30)


def test_parallel_seed(config):
    parallel_seed_test(lambda: coopenv.parallel_env(**config), num_cycles=10)


def test_aec_seed(config):
    seed_test(lambda: coopenv.env(**config), num_cycles=10)


def test_max_cycles():
    class Module:  # max_cycles_test wants a module with env() and parallel_env()
        @staticmethod
        def env(**kw):
            return coopenv.env(**{**FAST, **kw})

        @staticmethod
        def parallel_env(**kw):
            return coopenv.parallel_env(**{**FAST, **kw})

    max_cycles_test(Module)


def test_render(config):
    render_test(lambda render_mode=None: coopenv.env(render_mode=render_mode, **config))


def pixels_of(image: np.ndarray, colour: str) -> int:
    """How many pixels of ``image`` have exactly the colour ``#rrggbb``."""
    rgb = [int(colour[k:k + 2], 16) for k in (1, 3, 5)]
    return int((image == rgb).all(axis=-1).sum())


def test_the_render_shows_every_vehicle_and_the_links_served():
    env = coopenv.parallel_env(render_mode="rgb_array", **FAST)
    env.reset(seed=1)
    start = env.render()
    assert start.shape == (640, 640, 3) and start.dtype == np.uint8
    assert 0.02 < (start != 255).any(axis=-1).mean() < 0.5  # points, boxes and markers on a white ground
    for k in range(len(env.agents)):
        assert pixels_of(start, VEHICLE_COLOURS[k]) > 0, f"no pixel of vehicle {k}'s colour"
    assert not any(pixels_of(start, colour) for colour in LINK_COLOURS.values())  # nothing served yet
    _, _, _, _, infos = env.step({a: np.ones(env.partners, dtype=np.int64) for a in env.agents})  # boxes
    assert all((i["served"][i["partner"] >= 0] == 1).all() for i in infos.values())
    boxes = env.render()
    assert pixels_of(boxes, LINK_COLOURS["boxes"]) > 0 and not pixels_of(boxes, LINK_COLOURS["sparse"])
    env.step({a: np.full(env.partners, 2) for a in env.agents})  # the smallest sparse maps
    sparse = env.render()
    assert pixels_of(sparse, LINK_COLOURS["sparse"]) > 0 and not pixels_of(sparse, LINK_COLOURS["boxes"])
    assert (start != boxes).any(axis=-1).mean() > 0.01  # the traffic moved


def test_metadata_and_spaces():
    env = coopenv.parallel_env(**FAST)
    assert env.metadata["name"] == "coop_perception_v0"
    assert env.observation_space("cav0") is env.observation_space("cav0")
    assert env.action_space("cav1").nvec.tolist() == [6, 6, 6]  # nothing, boxes, three sparse sizes, full
    assert coopenv.parallel_env(levels=(0.1,), **FAST).action_space("cav1").nvec.tolist() == [4, 4, 4]
    whom = coopenv.parallel_env(action_mode="whom", **FAST)
    assert whom.action_space("cav0").n == 3


def test_gymnasium_make_and_checkers(recording):
    import gymnasium
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    for env_id, kwargs in (("coopenv/CoopPerception-v0", FAST),
                           ("coopenv/CoopPerceptionReplay-v0", replay_config(recording))):
        env = gymnasium.make(env_id, **kwargs)
        gym_check(env.unwrapped, skip_render_check=True)
        sb3_check(env.unwrapped)
        observation, _ = env.reset(seed=3)
        assert env.observation_space.contains(observation)
        observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert isinstance(reward, float) and "quality" in info
    for variant in ("Intersection", "Highway", "Roundabout"):
        env = gymnasium.make(f"coopenv/CoopPerception{variant}-v0", **FAST)
        env.reset(seed=0)
        env.step(env.action_space.sample())


def rollout(env, seed, steps, policy_seed=0):
    rng = np.random.default_rng(policy_seed)
    observations, _ = env.reset(seed=seed)
    record = [{a: o.copy() for a, o in observations.items()}]
    for _ in range(steps):
        if not env.agents:
            break
        actions = {a: rng.integers(0, 4, env.partners) for a in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
        record.append(({a: o.copy() for a, o in observations.items()}, rewards,
                       {a: (i["bytes"], i["served"].tolist(), i["quality"]) for a, i in infos.items()}))
    return record


def same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, tuple | list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def test_deterministic_over_many_steps():
    a = rollout(coopenv.parallel_env(**FAST), seed=5, steps=10)
    b = rollout(coopenv.parallel_env(**FAST), seed=5, steps=10)
    c = rollout(coopenv.parallel_env(**FAST), seed=6, steps=10)
    assert len(a) == 11 and same(a, b) and not same(a, c)


def test_cached_runs_equal_live_runs():
    live = rollout(coopenv.parallel_env(**FAST), seed=2, steps=11)
    cached_env = coopenv.parallel_env(cache=2, **FAST)
    first = rollout(cached_env, seed=2, steps=11)
    rollout(cached_env, seed=9, steps=3)
    again = rollout(cached_env, seed=2, steps=11)  # served from the cache
    assert same(live, first) and same(live, again)
    assert cached_env._cache.keys() == [(9, None), (2, None)]


def test_budget_serves_cheapest_first_and_penalises_drops():
    env = coopenv.parallel_env(budget=30_000, cost_weight=1.0, **FAST)  # room for one 10 % sparse map, never a full one
    env.reset(seed=1)
    actions = {a: np.array([5, 4, 4]) for a in env.agents}
    _, rewards, _, _, infos = env.step(actions)
    for agent, info in infos.items():
        assert info["bytes"] <= 30_000
        assert env.levels.full not in info["served"]
        assert info["dropped"].sum() >= 1
        expected = info["quality"] - info["quality_ego"] - info["bytes"] / 30_000 - 0.1 * info["dropped"].sum()
        assert rewards[agent] == pytest.approx(expected)


def test_shared_channel_caps_the_airtime():
    env = coopenv.parallel_env(budget=50_000, shared_channel=True, map_compensation="none", **FAST)
    env.reset(seed=1)  # the four CAVs in range of each other: one medium
    _, _, _, _, infos = env.step({a: np.array([4, 4, 4]) for a in env.agents})
    assert len({i["airtime_bytes"] for i in infos.values()}) == 1
    assert 0 < next(iter(infos.values()))["airtime_bytes"] <= 50_000
    served = sum(int((i["served"] > 0).sum()) for i in infos.values())
    queued = sum(int(i["queued"].sum()) for i in infos.values())
    assert 0 < served < 12 and queued > 0


def test_more_data_finds_more():
    # room for one full map (401 kB on the default 89.6 m square) per receiver; a 32-channel LiDAR
    env = coopenv.parallel_env(detector="oracle", budget=500_000, cost_weight=0.0, drop_penalty=0.0,
                               quality="recall", cache=1, max_cycles=12, conditions="ideal", shared_channel=False,
                               memory=0)
    totals = {}
    for level in (0, 1, 2, 3, 4, 5):
        env.reset(seed=4)
        recall = []
        for _ in range(10):
            _, _, _, _, infos = env.step({a: np.array([level, 0, 0]) for a in env.agents})
            recall += [i["quality"] - i["quality_ego"] for i in infos.values()]
        totals[level] = np.mean(recall)
    assert totals[0] == 0.0
    assert totals[5] >= totals[4] >= totals[3] >= totals[2] >= 0.0 and totals[5] > 0.0


def test_infos_have_the_same_fixed_shape_keys_on_reset_and_every_step():
    """What a MARL library builds tensor specs from: reset's keys, each a number or an array per partner slot."""
    env = coopenv.parallel_env(**FAST, budget=30_000)
    _, reset_infos = env.reset(seed=0)
    assert env.details() == {}

    def shapes(infos):
        return {a: {k: np.shape(v) for k, v in i.items()} for a, i in infos.items()}

    expected = shapes(reset_infos)
    assert expected["cav0"]["served"] == (env.partners,) and expected["cav0"]["pose_error"] == (env.partners, 3)
    assert all(np.isscalar(v) or isinstance(v, np.ndarray) for i in reset_infos.values() for v in i.values())
    for _ in range(3):
        _, _, _, _, infos = env.step({a: np.array([5, 4, 1]) for a in env.agents})
        assert shapes(infos) == expected
    details = env.details()
    for agent, info in infos.items():
        rich = details[agent]
        assert rich["detections"]["boxes"].shape == (info["detections"], 7)
        assert rich["ground_truth"]["boxes"].shape[1] == 7
        names = [env.possible_agents[k] for k in info["partner"] if k >= 0]
        assert {names[s]: env.levels.names[v] for s, v in enumerate(info["served"][:len(names)]) if v} \
            == rich["served"]
        assert sorted(names[s] for s in np.flatnonzero(info["dropped"])) == rich["dropped"]
        assert info["bytes"] == rich["bytes"] and info["quality"] == rich["quality"]
    rich_env = coopenv.parallel_env(**FAST, budget=30_000, infos="rich")
    rich_env.reset(seed=0)
    for _ in range(3):
        _, _, _, _, rich_infos = rich_env.step({a: np.array([5, 4, 1]) for a in rich_env.agents})
    assert same(rich_infos, details)
    with pytest.raises(ValueError, match="infos must be 'flat' or 'rich'"):
        coopenv.parallel_env(**FAST, infos="dicts")


def test_the_bev_raster_shows_own_detections_and_the_partners():
    """Channel 0 holds the agent's own detection scores, 1 its partners' box centres, 2 the partners' positions
    (the slots' dx, dy of the vector observation), each in the cell of its x, y and nowhere else."""
    env = coopenv.parallel_env(observation="dict", **FAST)
    observations, _ = env.reset(seed=3)
    x0, y0, x1, y1 = env.backend.extent
    reach = env.config.scene.communication_range
    filled = np.zeros(3, dtype=int)
    for agent, observation in observations.items():
        assert env.observation_space(agent).contains(observation)
        own, bev = observation["vector"][:len(EGO)], observation["bev"]
        assert bev.shape == (3, 32, 32)
        boxes = round(float(own[EGO.index("boxes")]) * 50)
        if boxes:
            assert 0 < np.count_nonzero(bev[0]) <= boxes
            assert bev[0].max() == pytest.approx(own[EGO.index("max_score")], abs=1e-6)
        else:
            assert not bev[0].any()
        slots = slot_features(observation)
        valid = slots[:, SLOT.index("valid")] == 1
        xy = slots[valid][:, [SLOT.index("dx"), SLOT.index("dy")]] * reach
        inside = xy[(xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)]
        cells = np.floor((inside - [x0, y0]) / [x1 - x0, y1 - y0] * 32).astype(int)
        expected = np.zeros((32, 32), dtype=np.float32)
        expected[cells[:, 1], cells[:, 0]] = 1.0
        np.testing.assert_array_equal(bev[2], expected)
        assert set(np.unique(bev[1])) <= {0.0, 1.0} and (valid.any() or not bev[1].any())
        filled += [np.count_nonzero(c) for c in bev]
    assert (filled > 0).all(), f"seed 3 no longer puts content in every channel: {filled}"


def test_whom_mode_asks_the_chosen_partner_for_its_full_map():
    env = coopenv.parallel_env(action_mode="whom", budget=900_000, shared_channel=False, **FAST)  # a full map each
    observations, _ = env.reset(seed=3)
    _, _, _, _, infos = env.step({a: np.array([1, 0, 0], dtype=np.int8) for a in env.agents})
    asked = 0
    for agent, info in infos.items():
        nearest = slot_features(observations[agent])[0, SLOT.index("valid")] == 1
        assert info["requested"].tolist() == ([env.levels.full, 0, 0] if nearest else [0, 0, 0])
        np.testing.assert_array_equal(info["served"], info["requested"])
        asked += nearest
    assert asked >= 2


def test_bad_actions_and_stepping_after_the_end():
    env = coopenv.parallel_env(**{**FAST, "max_cycles": 2})
    env.reset(seed=0)
    good = {a: np.zeros(3, dtype=np.int64) for a in env.agents}
    for bad, message in (({**good, "cav0": np.zeros(2)}, "shape"),
                         ({**good, "cav0": np.array([0, 6, 0])}, r"\[0, 5\]"),
                         ({**good, "cav0": np.array([0.5, 0, 0])}, "integers"),
                         ({k: v for k, v in good.items() if k != "cav1"}, "no action for live agent 'cav1'")):
        with pytest.raises(ValueError, match=message):
            env.step(bad)
    env.step(good)
    _, _, _, truncations, _ = env.step(good)
    assert all(truncations.values()) and env.agents == []
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(good)
    env.reset(seed=0)
    env.step(good)


def test_a_cav_that_leaves_a_replay_terminates(recording, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(recording, copy)
    episode = sorted(p for p in copy.iterdir() if p.is_dir())[0]
    leaving = sorted(p for p in episode.iterdir() if p.is_dir())[-1]
    for stale in sorted(leaving.glob("*.yaml"))[2:]:
        stale.unlink()
        stale.with_suffix(".pcd").unlink()
    env = coopenv.parallel_env(detector="oracle", data_dir=str(copy), max_cycles=12)
    env.reset(seed=0, options={"episode": episode.name})
    assert len(env.agents) == 3
    for step in range(3):
        before = list(env.agents)
        _, _, terminations, _, _ = env.step({a: np.zeros(env.partners, dtype=np.int64) for a in env.agents})
        left = [a for a, done in terminations.items() if done]
        assert left == ([] if step < 1 else [a for a in before if a not in env.agents])
    assert len(env.agents) == 2
    with pytest.raises(ValueError, match="live traffic"):
        coopenv.parallel_env(**FAST).reset(seed=0, options={"episode": "x"})


@pytest.mark.parametrize("kwargs, message", [
    ({"budget": "5g"}, "budget"), ({"action_mode": "all"}, "action_mode"), ({"quality": "mAP"}, "quality"),
    ({"observation": "image"}, "observation"), ({"max_cycles": 0}, "max_cycles"),
    ({"render_mode": "ansi"}, "render_mode"),
    ({"n_cavs": 1}, "n_cavs"), ({"detector": 3}, "detector"),
])
def test_bad_configuration(kwargs, message):
    with pytest.raises(ValueError, match=message):
        coopenv.parallel_env(**{**FAST, **kwargs})


def tiny_detector():
    import dataclasses

    import torch

    from perception.models.config import BackboneConfig, load_preset
    from perception.models.detector import CooperativeDetector

    torch.manual_seed(0)
    config = dataclasses.replace(load_preset("lite"), point_range=(-25.6, -25.6, -3.0, 25.6, 25.6, 1.0),
                                 pfn_channels=8, shrink_channels=16, compression_ratio=4,
                                 backbone=BackboneConfig((1, 1, 1), (2, 2, 2), (8, 16, 16), (1, 2, 4), (8, 8, 8)))
    return CooperativeDetector(config, "sada").eval()


def test_learned_backend_from_an_instance_and_a_checkpoint(tmp_path):
    detector = tiny_detector()
    short = {**SCENE, "max_cycles": 4}
    live = rollout(coopenv.parallel_env(detector=detector, **short), seed=3, steps=4)
    cached_env = coopenv.parallel_env(detector=detector, cache=1, **short)
    assert same(live, rollout(cached_env, seed=3, steps=4)) and same(live, rollout(cached_env, seed=3, steps=4))
    path = tmp_path / "tiny.pt"
    detector.save(path)
    env = coopenv.parallel_env(detector=str(path), **short)
    env.reset(seed=3)
    _, _, _, _, infos = env.step({a: np.array([5, 4, 1]) for a in env.agents})
    assert env.backend.name == "lite-sada" and infos["cav0"]["budget"] == 90_000
    full = env.levels.cost(env.backend.payload, 0)[env.levels.full]
    assert full == 32 + 64 * 64 * 4 * 2  # a 64 x 64 map of 16 / 4 channels in float16
    with pytest.raises(FileNotFoundError):
        coopenv.parallel_env(detector=str(tmp_path / "missing.pt"), **SCENE)


def test_environments_with_one_detector_share_a_cache():
    from coopenv.backends import OracleBackend
    from coopenv.episode_cache import EpisodeCache

    backend, cache = OracleBackend(), EpisodeCache(2)
    tight = coopenv.parallel_env(detector=backend, cache=cache, budget="dsrc-3.6", **SCENE)
    loose = coopenv.parallel_env(detector=backend, cache=cache, budget="dsrc-27", **SCENE)
    a, _ = tight.reset(seed=1)
    b, _ = loose.reset(seed=1)
    assert len(cache) == 1  # rolled once, seen through two budgets
    assert not np.array_equal(a["cav0"], b["cav0"])  # costs are fractions of each one's budget
    with pytest.raises(ValueError, match="episode cache holds work of"):
        coopenv.parallel_env(detector=OracleBackend(), cache=cache, **SCENE)


def test_infos_carry_the_reward_terms_and_a_custom_reward_replaces_the_default():
    from coopenv.rewards import Reward

    class Flat(Reward):
        def terms(self, outcome):
            return {"flat": np.ones(len(outcome.quality))}

    env = coopenv.parallel_env(**FAST)
    env.reset(seed=3)
    _, rewards, _, _, infos = env.step({a: np.full(env.partners, 5) for a in env.agents})
    for agent, info in infos.items():
        terms = {key: value for key, value in info.items() if key.startswith("reward_")}
        assert set(terms) == {"reward_gain", "reward_bytes", "reward_dropped"}
        assert sum(terms.values()) == pytest.approx(rewards[agent])
    custom = coopenv.parallel_env(**FAST, reward=Flat())
    custom.reset(seed=3)
    _, rewards, _, _, infos = custom.step({a: np.full(custom.partners, 5) for a in custom.agents})
    assert set(rewards.values()) == {1.0} and all(i["reward_flat"] == 1.0 for i in infos.values())
    _, infos = custom.reset(seed=3)
    assert all(i["reward_flat"] == 0.0 and "reward_gain" not in i for i in infos.values())
    with pytest.raises(ValueError, match="reward"):
        coopenv.parallel_env(**FAST, reward=lambda outcome: 0)


def test_the_gymnasium_view_takes_any_baseline_as_the_others_policy():
    import gymnasium

    env = gymnasium.make("coopenv/CoopPerception-v0", others="knapsack", action_mode="whom", **FAST)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.int8))
    assert not info["requested"].any()
    with pytest.raises(ValueError, match="others must be one of"):
        gymnasium.make("coopenv/CoopPerception-v0", others="nearest", **FAST)


@pytest.mark.parametrize("kwargs, message", [
    ({"shared_channel": "False"}, "shared_channel"), ({"team_reward": "False"}, "team_reward"),
    ({"partners": 4}, "partners"), ({"partners": 0}, "partners"), ({"partners": 1.5}, "partners"),
    ({"communication_range": float("nan")}, "communication_range"), ({"communication_range": 0}, "communication_range"),
    ({"budget": 0.5}, "budget"), ({"cost_weight": float("nan")}, "cost_weight"),
    ({"drop_penalty": float("inf")}, "drop_penalty"), ({"memory": -1}, "memory"), ({"memory": 11}, "memory"),
    ({"memory": 1.0}, "memory"),
])
def test_options_python_would_accept_silently_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        coopenv.parallel_env(**{**FAST, **kwargs})


def test_seeds_must_be_integers_and_the_replay_id_needs_a_recording():
    import gymnasium

    env = coopenv.parallel_env(**FAST)
    for bad in (1.5, -1, "3", True):
        with pytest.raises(ValueError, match="seed"):
            env.reset(seed=bad)
    with pytest.raises(ValueError, match="data_dir"):
        gymnasium.make("coopenv/CoopPerceptionReplay-v0", **FAST)


def test_the_aec_view_checks_each_action_when_its_agent_steps():
    aec = coopenv.env(**FAST)
    aec.reset(seed=0)
    first = aec.agent_selection
    with pytest.raises(ValueError, match=f"action of {first!r}"):
        aec.step(np.array([9, 0, 0]))


def test_a_cached_recording_may_ask_for_any_number_of_frames_and_a_finished_agents_action_is_ignored(recording):
    env = coopenv.parallel_env(detector="oracle", data_dir=str(recording), max_cycles=10 ** 12, cache=1)
    env.reset(seed=0)
    assert len(env._episode) == 6  # the recording's length bounds the pre-roll
    agents, steps = list(env.agents), 0
    while env.agents:
        env.step({a: np.zeros(env.partners, dtype=np.int64) for a in agents})  # every agent, finished or not
        steps += 1
    assert steps == 6
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no agent of this scene: 'cav99'"):
        env.step({**{a: np.zeros(env.partners, dtype=np.int64) for a in env.agents}, "cav99": np.zeros(2)})
