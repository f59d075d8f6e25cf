from pathlib import Path

import numpy as np
import pytest

import coopenv
from coopenv.baselines import make_policy, policy_names
from coopenv.lidar import LidarSimulator
from policies.compare import evaluate, markdown_table, pareto_front, pareto_plot, sweep, write_csv
from policies.sb3 import PaddedAgents, SB3Policy, make_vec_env, train

FAST = {"detector": "oracle", "lidar": LidarSimulator(8, 256), "max_cycles": 15, "infos": "rich"}


@pytest.mark.parametrize("mode", ["levels", "whom"])
def test_baselines_fit_the_action_spaces(mode):
    env = coopenv.parallel_env(action_mode=mode, **FAST)
    observations, _ = env.reset(seed=0)
    for name in policy_names():
        policy = make_policy(name, action_mode=mode)
        for agent, observation in observations.items():
            assert env.action_space(agent).contains(policy.act(observation)), name


@pytest.mark.parametrize("name", ["where2comm", "where2comm-fresh", "when2com", "knapsack", "oldest-first"])
@pytest.mark.parametrize("budget", ["dsrc-3.6", "cv2x-7.2", 25_000])
def test_budget_aware_baselines_never_get_dropped(name, budget):
    env = coopenv.parallel_env(budget=budget, **FAST)
    policy = make_policy(name)
    observations, _ = env.reset(seed=2)
    for _ in range(8):
        observations, _, _, _, infos = env.step({a: policy.act(o) for a, o in observations.items()})
        for info in infos.values():
            assert info["dropped"] == [] and info["bytes"] <= info["budget"]


@pytest.mark.parametrize("budget", ["dsrc-3.6", "cv2x-7.2"])
def test_the_latency_aware_where2comm_gets_only_maps_that_arrive_within_the_frame(budget):
    """It reads each link's delay: under a delay drawn per link (``at-least-delay``) every map it is served whose
    handshake arrived within the frame is one frame old (latency at most 100 ms), where where2comm's
    largest-that-fits gets maps two frames old on the same frames; under the default's fixed 100 ms every map is
    one frame old whatever its size, and it asks for maps still."""
    def served(name, conditions):
        env = coopenv.parallel_env(budget=budget, conditions=conditions, **FAST)
        policy = make_policy(name)
        observations, _ = env.reset(seed=3)
        out = []
        for _ in range(10):
            observations, _, _, _, infos = env.step({a: policy.act(o) for a, o in observations.items()})
            out += [(ms, info["served"][k]) for info in infos.values() for k, ms in info["latency_ms"].items()
                    if info["served"][k] != "boxes"]
        return out

    fresh, plain = served("where2comm-fresh", "at-least-delay"), served("where2comm", "at-least-delay")
    assert len(fresh) > 40 and sum(ms > 100.0 for ms, _ in fresh) < sum(ms > 100.0 for ms, _ in plain)
    assert sum(ms <= 100.0 for ms, _ in fresh) / len(fresh) > 0.85
    assert len(served("where2comm-fresh", "v2x-vit")) > 40


def test_the_age_of_information_rule_asks_its_partners_in_turn():
    """oldest-first asks one partner a frame, the one whose last data are oldest: every partner in turn."""
    env = coopenv.parallel_env(budget="dsrc-27", memory=3, **FAST)
    policy = make_policy("oldest-first")
    observations, _ = env.reset(seed=1)
    asked = []
    for _ in range(6):
        actions = {a: policy.act(o) for a, o in observations.items()}
        observations, _, _, _, infos = env.step(actions)
        asked.append(sorted(infos["cav0"]["requested"]))
    assert all(len(partners) == 1 for partners in asked)
    partners = sum(1 for s in env.unwrapped._now().slots[env.unwrapped._now().index["cav0"]] if s >= 0)
    assert len({p for a in asked[:partners] for p in a}) == partners  # none asked twice before all were asked


def test_unbounded_baselines_ask_and_get_dropped():
    env = coopenv.parallel_env(budget="cv2x-7.2", **FAST)
    policy = make_policy("all-full")
    observations, _ = env.reset(seed=2)
    _, _, _, _, infos = env.step({a: policy.act(o) for a, o in observations.items()})
    assert all(set(i["requested"].values()) <= {"full"} for i in infos.values())
    assert any(i["dropped"] for i in infos.values())  # a 205 kB map never fits 90 kB


def test_evaluation_is_reproducible_and_tabulated(tmp_path):
    a = evaluate(make_policy("knapsack"), episodes=2, seed=5, **FAST)
    b = evaluate(make_policy("knapsack"), episodes=2, seed=5, **FAST)
    assert a == b and a.agent_frames == 2 * 15 * 4 and a.episodes == 2
    assert 0 <= a.ap_vehicle_50 <= 100 and a.mbit_per_s == pytest.approx(a.bytes_per_frame * 8 * 10 / 1e6)
    results = sweep({"none": make_policy("none"), "boxes": make_policy("boxes")}, budgets=("dsrc-3.6", "dsrc-27"),
                    episodes=1, **{k: v for k, v in FAST.items() if k != "detector"})
    assert [(r.policy, r.budget) for r in results] == [("none", "dsrc-3.6"), ("boxes", "dsrc-3.6"),
                                                       ("none", "dsrc-27"), ("boxes", "dsrc-27")]
    assert results[0].bytes_per_frame < results[1].bytes_per_frame
    assert "| boxes | dsrc-27 |" in markdown_table(results)
    write_csv(results, tmp_path / "r.csv")
    assert (tmp_path / "r.csv").read_text().count("\n") == 5
    pareto_plot(results, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_pareto_front():
    assert pareto_front([(1, 5), (2, 4), (0.5, 1), (3, 9), (3, 2)]) == [(0.5, 1), (1, 5), (3, 9)]


def test_vector_env_fixes_seeding_casts_and_truncation():
    env = make_vec_env(2, action_mode="whom", **{**FAST, "max_cycles": 3})
    env.seed(7)
    first = env.reset()
    env.seed(7)
    assert np.array_equal(first, env.reset())
    assert not np.array_equal(first[:4], first[4:])  # the two copies got different seeds
    actions = np.ones((env.num_envs, 3), dtype=np.float32)  # what PPO's Bernoulli gives MultiBinary
    for _ in range(3):
        _, rewards, dones, infos = env.step(actions)
    assert dones.all() and all(i["TimeLimit.truncated"] for i in infos) and "terminal_observation" in infos[0]


def test_padded_agents_keep_a_leaving_cav(tmp_path):
    from coopenv.export import export
    from coopenv.sources.highway import HighwaySource

    out = tmp_path / "rec"
    export(lambda: HighwaySource("intersection", n_cavs=3, seed=0, lidar=LidarSimulator(8, 256), episode_frames=5),
           out, scenario="intersection", episodes=1, frames=5, seed=0, progress=False)
    episode = next(p for p in out.iterdir() if p.is_dir())
    leaving = sorted(p for p in episode.iterdir() if p.is_dir())[-1]
    for stale in sorted(leaving.glob("*.yaml"))[1:]:
        stale.unlink()
        stale.with_suffix(".pcd").unlink()
    padded = PaddedAgents(coopenv.parallel_env(detector="oracle", data_dir=str(out), max_cycles=5))
    observations, _ = padded.reset(seed=0)
    assert set(observations) == set(padded.possible_agents)
    _, rewards, terminations, _, _ = padded.step({a: np.zeros(2, dtype=np.int64) for a in padded.agents})
    gone = [a for a in padded.possible_agents if a not in padded.env.agents]
    assert gone and all(terminations[a] for a in gone)
    observations, rewards, terminations, _, _ = padded.step({a: np.zeros(2, dtype=np.int64) for a in padded.agents})
    assert all(rewards[a] == 0.0 and terminations[a] and not observations[a].any() for a in gone)


class SmallestMapFromEveryone:
    """The constant rule a network that ignores its observation can learn: the smallest sparse map from every
    slot (on the slice below it scores at the top of the fixed rules, with the latency-aware where2comm)."""

    def act(self, observation):
        return np.full(3, 2)


class Recorded:
    """``policy``, keeping every action it takes."""

    def __init__(self, policy):
        self.policy, self.actions = policy, []

    def act(self, observation):
        action = self.policy.act(observation)
        self.actions.append(tuple(np.asarray(action).tolist()))
        return action


def test_a_short_ppo_run_beats_requesting_nothing_boxes_and_random_on_held_out_seeds():
    """With the oracle and the default 32-channel LiDAR (where maps pay), 4,096 steps of parameter-shared
    PPO on 4 pre-rolled scenes beat requesting nothing, boxes from everyone and random requests on two seeds it
    never saw, and come within 0.01 of the best fixed rule that matters there: where2comm, the latency-aware
    where2comm and the constant smallest map from everyone (the others score below boxes on these seeds:
    all-full and nearest-k below nothing, knapsack as boxes, when2com below). Its actions follow its observations
    (a network that ignores them, one constant action, can score as the constant rule but is not what PPO
    learned). In the world these claims were measured in: lite's 64 m square, highway-env's own traffic, a budget
    per receiver without a memory."""
    from coopenv.backends import OracleBackend

    config = {"detector": OracleBackend("lite"), "max_cycles": 20, "cache": 4, "episode_seeds": 4,
              "shared_channel": False, "memory": 0,
              "source_options": {"env_config": {"initial_vehicle_count": 10, "spawn_probability": 0.6}}}
    model = train("ppo", total_timesteps=4096, env_config=config, n_envs=2, seed=0, progress_bar=False,
                  algo_kwargs={"n_steps": 256, "batch_size": 256, "gamma": 0.0})
    evaluation = {k: v for k, v in config.items() if k not in ("cache", "episode_seeds")}
    recorded = Recorded(SB3Policy(model))
    ppo = evaluate(recorded, "ppo", episodes=2, seed=100, **evaluation).mean_reward
    rules = {name: make_policy(name) for name in ("none", "random", "boxes", "where2comm", "where2comm-fresh")}
    rules["smallest-map"] = SmallestMapFromEveryone()
    baselines = {name: evaluate(rule, name, episodes=2, seed=100, **evaluation).mean_reward
                 for name, rule in rules.items()}
    for name in ("none", "random", "boxes"):
        assert ppo > baselines[name] + 0.02, (name, ppo, baselines)
    assert ppo >= max(baselines.values()) - 0.01, (ppo, baselines)
    # The actions vary with the observation: several distinct actions, none taken on nearly every agent-step.
    counts = np.unique(np.array(recorded.actions), axis=0, return_counts=True)[1]
    assert len(counts) >= 4 and counts.max() < 0.8 * len(recorded.actions), counts


def test_dict_observations_train_with_multi_input_policy(tmp_path):
    config = {**FAST, "observation": "dict", "max_cycles": 8}
    model = train("ppo", total_timesteps=256, env_config=config, seed=0, progress_bar=False, log_dir=tmp_path,
                  checkpoint_every=128, algo_kwargs={"n_steps": 64, "batch_size": 64})
    assert type(model.policy).__name__ == "MultiInputActorCriticPolicy"
    assert list((tmp_path / "checkpoints").glob("*.zip"))
    from policies.sb3 import load_policy, save_policy

    env = coopenv.parallel_env(**config)
    save_policy(model, tmp_path / "m.pt", env, name="tiny")
    policy = load_policy(tmp_path / "m.pt")
    observations, _ = env.reset(seed=0)
    for agent, observation in observations.items():
        np.testing.assert_array_equal(policy.act(observation), SB3Policy(model).act(observation))
        assert env.action_space(agent).contains(policy.act(observation))
    (tmp_path / "bad.pt").write_bytes(b"nope")
    with pytest.raises(ValueError, match="bad.pt"):
        load_policy(tmp_path / "bad.pt")


def test_copies_with_their_own_budgets_share_one_detector_and_cache():
    env = make_vec_env(3, env_configs=[{"budget": "dsrc-3.6"}, {"budget": "cv2x-7.2"}, {"budget": "dsrc-27"}],
                       cache=2, episode_seeds=2, **FAST)
    inner = [v.par_env.env for v in env.venv.vec_envs]
    assert [e.budget for e in inner] == [45_000, 90_000, 337_500]
    assert len({id(e.backend) for e in inner}) == 1 and len({id(e._cache) for e in inner}) == 1
    env.seed(0)
    env.reset()
    assert len(inner[0]._cache) <= 2


SHIPPED_POLICY = Path(__file__).resolve().parents[2] / "policies" / "weights" / "ppo-lite-wide-sada-gate.pt"


@pytest.mark.parametrize("change, message", [
    ({"partners": 10**7}, "partners must be an integer from 1 to 256, got 10000000"),
    ({"partners": "3"}, "partners must be an integer from 1 to 256, got '3'"),
    ({"observation": "dict", "bev_size": 10**5}, "bev_size must be an integer from 1 to 1024"),
    ({"net_arch": {"pi": [1 << 20, 1 << 20], "vf": [64]}}, "its net_arch needs at least .* weights for 74 inputs"),
    ({"net_arch": "64x64"}, "net_arch must be"),
    ({"levels": 5}, "levels must be a list of sparse cell fractions, got 5"),
    ({"levels": [0.5, 0.1]}, "levels must be distinct ascending fractions"),
    ({"extra": [1]}, "extra must be a mapping"),
    ({"state_dict": [1, 2]}, "state_dict must map parameter names to tensors"),
    ({"observation": "weird"}, "observation must be one of flat, dict, got 'weird'"),
    ({"action_mode": None}, "action_mode must be one of levels, whom"),
    ({"net_arch": None}, "it lacks net_arch"),
], ids=["huge-partners", "partners-string", "huge-bev", "huge-net-arch", "net-arch-string", "levels-int",
        "levels-order", "extra-list", "state-dict-list", "observation-name", "action-mode-none", "no-net-arch"])
def test_policy_files_with_wrong_types_or_sizes_are_named_before_anything_is_built(tmp_path, change, message):
    import torch

    from policies.sb3 import load_policy

    saved = {**torch.load(SHIPPED_POLICY, weights_only=True), **change}
    saved = {key: value for key, value in saved.items() if value is not None or key != "net_arch"}
    torch.save(saved, tmp_path / "p.pt")
    with pytest.raises(ValueError, match=f"p.pt: not a valid policy file for this project: {message}"):
        load_policy(tmp_path / "p.pt")


@pytest.mark.parametrize("version, layout", [("coopenv-policy/1", "four request levels"),
                                             ("coopenv-policy/2", "before each slot's link delay"),
                                             ("coopenv-policy/3", "before the shared medium's queues")])
def test_a_policy_file_of_an_earlier_format_says_to_retrain(tmp_path, version, layout):
    import torch

    from policies.sb3 import load_policy

    torch.save({**torch.load(SHIPPED_POLICY, weights_only=True), "format": version}, tmp_path / "p.pt")
    with pytest.raises(ValueError, match=f"p.pt: a policy for .*{layout}.*retrain it with `coopenv train-policy`"):
        load_policy(tmp_path / "p.pt")


def test_policy_files_with_objects_are_refused_without_the_unsafe_hint(tmp_path):
    import pickle

    from policies.sb3 import load_policy

    # len, not print: Ray (imported by other tests of the session) replaces builtins.print with its own
    (tmp_path / "p.pt").write_bytes(pickle.dumps({"format": "coopenv-policy/4", "hook": len}, protocol=2))
    with pytest.raises(ValueError, match="p.pt: not a valid policy file for this project") as error:
        load_policy(tmp_path / "p.pt")
    assert "GLOBAL len" in str(error.value)
    for hint in ("weights_only", "will likely succeed", "add_safe_globals", "trust"):
        assert hint not in str(error.value)


def test_the_shipped_policy_reproduces_its_recorded_held_out_reward():
    """Each shipped policy loads, acts in the default configuration with its detector, and gets the mean reward
    recorded when it was shipped on a held-out slice (a seed no training scene used); the recorded reward is
    above requesting nothing's (0 on any slice), so a policy that learned nothing could not have been shipped."""
    from policies.pretrained import HELD_OUT_SLICE, _manifest, held_out_reward, load_pretrained_policy

    for name, entry in _manifest()["policies"].items():
        recorded = entry["held_out"]
        assert {k: recorded[k] for k in HELD_OUT_SLICE} == HELD_OUT_SLICE
        assert recorded["mean_reward"] > 0.01
        assert held_out_reward(load_pretrained_policy(name), entry["detector"]) == pytest.approx(
            recorded["mean_reward"], abs=1e-6)


def test_training_starts_from_a_given_policy_and_refuses_other_spaces(tmp_path):
    """``train(init=...)`` (``coopenv train-policy --init``): with a zero learning rate the weights come out as
    they went in; a policy for other spaces is refused, naming the argument."""
    import torch

    from policies.sb3 import load_policy, save_policy

    config = {**FAST, "max_cycles": 6}
    first = train("ppo", total_timesteps=128, env_config=config, seed=0, progress_bar=False,
                  algo_kwargs={"n_steps": 32, "batch_size": 32, "policy_kwargs": {"net_arch": [16]}})
    save_policy(first, tmp_path / "first.pt", coopenv.parallel_env(**config))
    start = load_policy(tmp_path / "first.pt")
    again = train("ppo", total_timesteps=128, env_config=config, seed=1, progress_bar=False, init=start,
                  algo_kwargs={"n_steps": 32, "batch_size": 32, "learning_rate": 0.0})
    for key, value in first.policy.state_dict().items():
        assert torch.equal(again.policy.state_dict()[key], value), key
    with pytest.raises(ValueError, match="init"):
        train("ppo", total_timesteps=64, env_config={**config, "partners": 2}, progress_bar=False, init=start,
              algo_kwargs={"n_steps": 32, "batch_size": 32})


def test_copies_in_worker_processes_step_as_in_one():
    budgets = [{"budget": "dsrc-3.6"}, {"budget": "cv2x-7.2"}, {"budget": "dsrc-27"}]
    runs = []
    for processes in (1, 2):
        env = make_vec_env(3, env_configs=budgets, processes=processes, **{**FAST, "max_cycles": 4})
        env.seed(3)
        steps = [env.reset()]
        rng = np.random.default_rng(0)
        for _ in range(4):
            actions = rng.integers(0, env.action_space.nvec, (env.num_envs, len(env.action_space.nvec)))
            observations, rewards, dones, _ = env.step(actions)
            steps += [observations, rewards, dones]
        env.close()
        runs.append(steps)
    for one, two in zip(*runs, strict=True):
        np.testing.assert_array_equal(one, two)
    assert not np.array_equal(runs[0][0][:4], runs[0][0][4:8])  # the copies differ (seeds and budgets)
    with pytest.raises(ValueError, match=r"processes must be from 1 to n_envs \(3\), got 4"):
        make_vec_env(3, processes=4, **FAST)
