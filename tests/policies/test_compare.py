"""The clairvoyant bound, the per-episode intervals of policies.compare and its Pareto plots."""

import dataclasses
import itertools

import numpy as np
import pytest
from matplotlib import colors
from matplotlib import image as mpimg
from matplotlib import pyplot as plt

import coopenv
from coopenv.baselines import make_policy
from coopenv.clairvoyant import Clairvoyant
from coopenv.lidar import LidarSimulator
from policies.compare import evaluate, markdown_table, pareto_plot, sweep, t_interval, write_csv

SCENE = {"lidar": LidarSimulator(8, 256), "max_cycles": 5}
BASELINES = ("none", "boxes", "all-full", "nearest-1", "where2comm", "knapsack", "random")


@pytest.mark.parametrize("shared_channel", [False, True])
def test_the_clairvoyant_bounds_every_baseline(shared_channel):
    policies = {name: make_policy(name) for name in BASELINES} | {"clairvoyant": Clairvoyant()}
    results = sweep(policies, budgets=("dsrc-3.6", "dsrc-27"), episodes=2, detector="oracle",
                    shared_channel=shared_channel, **SCENE)
    for budget in ("dsrc-3.6", "dsrc-27"):
        rewards = {r.policy: r.mean_reward for r in results if r.budget == budget}
        bound = rewards.pop("clairvoyant")
        assert all(bound >= reward for reward in rewards.values()), (budget, bound, rewards)
        assert bound > rewards["none"]  # it finds something worth asking for


def test_the_clairvoyant_searches_small_spaces_whole_and_its_step_is_remembered():
    """In "whom" mode an agent has 2 ** 3 actions: the clairvoyant picks the best of them (its reward is the
    best any action gives), and the step that follows fuses nothing anew (every receiver was previewed)."""
    env = coopenv.parallel_env(detector="oracle", action_mode="whom", budget="dsrc-27", cache=1, **SCENE)
    policy = Clairvoyant()
    observations, _ = env.reset(seed=0)
    while env.agents:
        every = [dict.fromkeys(env.agents, np.array(a)) for a in itertools.product((0, 1), repeat=env.partners)]
        best = {a: max(env.preview(joint)[a] for joint in every) for a in env.agents}
        actions = policy.act_all(env, observations)
        fused = env.fusion_memo.misses
        observations, rewards, _, _, _ = env.step(actions)
        assert env.fusion_memo.misses == fused
        assert rewards == best
    assert policy.previews > 0


def test_t_interval_is_the_textbook_one():
    # mean 0.3, s = sqrt(0.14 / 3), t(0.975, 3) = 3.1824 (tables): 3.1824 * 0.216025 / 2
    mean, half = t_interval([0.1, 0.3, 0.2, 0.6])
    assert mean == pytest.approx(0.3) and half == pytest.approx(0.343743, abs=1e-5)
    assert t_interval([1.0, 3.0]) == (2.0, pytest.approx(12.7062, abs=1e-4))  # s = sqrt(2), t(0.975, 1)
    assert t_interval([0.25]) == (0.25, None)
    # s = sqrt(2.5), t(0.975, 4) = 2.7764 and t(0.995, 4) = 4.6041 (tables)
    assert t_interval([0, 1, 2, 3, 4])[1] == pytest.approx(2.7764 * np.sqrt(2.5) / np.sqrt(5), abs=1e-4)
    assert t_interval([0, 1, 2, 3, 4], 0.99)[1] == pytest.approx(4.6041 * np.sqrt(2.5) / np.sqrt(5), abs=1e-4)
    with pytest.raises(ValueError, match="confidence"):
        t_interval([1.0, 2.0], 1.5)


def test_evaluations_carry_intervals_over_episodes(tmp_path):
    """Two episodes' interval is t(0.975, 1) * |x1 - x2| / 2 of what each episode gives on its own; an episode
    without vehicles has no AP and is left out of AP's."""
    policy = make_policy("where2comm")
    # lite's 64 m square at highway-env's own intersection traffic, whose seed 2 has no vehicle in anyone's range
    from coopenv.backends import OracleBackend

    scene = {**SCENE, "detector": OracleBackend("lite"),
             "source_options": {"env_config": {"initial_vehicle_count": 10, "spawn_probability": 0.6}}}
    one = [evaluate(policy, episodes=1, seed=s, **scene) for s in (0, 1, 2)]
    both = evaluate(policy, episodes=2, seed=0, **scene)
    for field, per_episode in (("reward", [r.reward_episode_mean for r in one[:2]]),
                               ("ap_vehicle_70", [r.ap_vehicle_70 for r in one[:2]])):
        assert getattr(both, f"{field}_episode_mean") == pytest.approx(np.mean(per_episode))
        assert getattr(both, f"{field}_ci95") == pytest.approx(12.7062 * abs(np.diff(per_episode)[0]) / 2, rel=1e-4)
        assert getattr(one[0], f"{field}_ci95") is None
    assert one[0].reward_episode_mean == pytest.approx(one[0].mean_reward)
    assert np.isnan(one[2].ap_vehicle_70)  # seed 2: no vehicle in anyone's ground truth
    second_and_third = evaluate(policy, episodes=2, seed=1, **scene)
    assert second_and_third.ap_vehicle_70_episode_mean == one[1].ap_vehicle_70
    assert second_and_third.ap_vehicle_70_ci95 is None and second_and_third.reward_ci95 is not None
    table = markdown_table([one[0], both]).splitlines()
    assert "±" not in table[2] and table[3].count("±") == 2 and "reward / episode" in table[0]
    write_csv([one[0], both], tmp_path / "r.csv")
    header, first, second = (tmp_path / "r.csv").read_text().splitlines()
    assert "reward_ci95" in header and "ap_vehicle_70_ci95" in header and ",," in first and ",," not in second


def coloured_pixels(path, colour, rows: slice) -> int:
    image = mpimg.imread(path)[rows, :, :3]
    return int((np.abs(image - np.array(colors.to_rgb(colour))).max(axis=-1) < 0.05).sum())


@pytest.mark.parametrize("log2", ["frame", "link"])
def test_the_log2_pareto_plot_draws_every_policy_even_where_points_coincide(tmp_path, log2):
    results = sweep({n: make_policy(n) for n in ("none", "boxes", "where2comm")}, budgets=("dsrc-3.6", 40_000),
                    episodes=1, detector="oracle", **SCENE)
    pareto_plot(results, tmp_path / "log2.png", log2=log2)
    image = mpimg.imread(tmp_path / "log2.png")
    assert len(np.unique(image.reshape(-1, image.shape[-1]), axis=0)) > 50  # not blank
    twin = [dataclasses.replace(results[2], policy="twin")]  # where2comm's point again, under another name
    pareto_plot(results[2:3] + twin, tmp_path / "twin.png", log2=log2)
    plot_area = slice(0, int(0.8 * mpimg.imread(tmp_path / "twin.png").shape[0]))  # above the legend
    for colour in (plt.cm.tab10(0), plt.cm.tab10(1)):
        assert coloured_pixels(tmp_path / "twin.png", colour, plot_area) > 20
    with pytest.raises(ValueError, match="log2"):
        pareto_plot(results, tmp_path / "bad.png", log2="bytes")
