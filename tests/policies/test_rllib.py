"""``coopenv train-policy --engine rllib``: RLlib's PPO module is SB3's policy network under other names, and a tiny
run on a remote env runner writes a policy.pt that loads, acts and evaluates like an SB3 one. One Ray session for the
module (starting Ray takes seconds)."""

import sys

import numpy as np
import pytest
import torch

from coopenv.cluster import ray_session
from coopenv.coop_perception import CoopPerceptionEnv
from policies.cli import main
from policies.pretrained import load_pretrained_policy
from policies.rllib import MODULE, NET_ARCH, ppo_config, sb3_state_dict
from policies.sb3 import load_policy, save_weights

CONFIG = {"detector": "oracle", "max_cycles": 8, "cache": 1, "episode_seeds": 1}


@pytest.fixture(scope="module")
def ray():
    with ray_session(None) as ray:
        yield ray


def test_the_rllib_module_converts_exactly_to_sb3s_policy_network(tmp_path):
    env = CoopPerceptionEnv(**CONFIG)
    observation, action = env.observation_space("cav0"), env.action_space("cav0")
    spec = ppo_config(CONFIG).get_multi_rl_module_spec(spaces={MODULE: (observation, action)})
    module = spec.build()[MODULE]
    save_weights(tmp_path / "p.pt", CONFIG, sb3_state_dict(module.state_dict()), NET_ARCH)
    policy = load_policy(tmp_path / "p.pt").model
    batch = torch.as_tensor(np.stack([observation.sample() for _ in range(16)]))
    with torch.no_grad():
        logits = module.forward_inference({"obs": batch})["action_dist_inputs"]
        latent_pi, latent_vf = policy.mlp_extractor(policy.extract_features(batch))
        torch.testing.assert_close(policy.action_net(latent_pi), logits)
        torch.testing.assert_close(policy.value_net(latent_vf).squeeze(-1), module.compute_values({"obs": batch}))
    greedy = np.stack([chunk.argmax(-1).numpy() for chunk in logits.split(action.nvec.tolist(), dim=-1)], axis=-1)
    np.testing.assert_array_equal(policy.predict(batch.numpy(), deterministic=True)[0], greedy)
    with pytest.raises(ValueError, match="RLlib's PPO module has weights"):
        sb3_state_dict({**module.state_dict(), "pi.net.mlp.1.weight": np.zeros(1)})


def test_each_runners_copies_take_their_budgets_in_turn_and_share_a_detector_and_cache():
    from types import SimpleNamespace

    from policies.rllib import EnvCopies

    budgets = [{"budget": "dsrc-3.6"}, {"budget": "cv2x-7.2"}, {"budget": "dsrc-27"}]
    runners = {}
    for worker in (1, 2):  # each runner unpickles its own creator
        make = EnvCopies(CONFIG, budgets, copies=2)
        runners[worker] = [make(SimpleNamespace(worker_index=worker)).par_env for _ in range(2)]
    assert [[e.budget for e in envs] for envs in runners.values()] == [[45_000, 90_000], [337_500, 45_000]]
    for envs in runners.values():
        assert len({id(e.backend) for e in envs}) == 1 and len({id(e._cache) for e in envs}) == 1
    assert runners[1][0].backend is not runners[2][0].backend


def test_a_tiny_rllib_run_saves_a_policy_that_loads_acts_and_evaluates(tmp_path, ray, capsys):
    out = tmp_path / "rllib"
    assert main(["train-policy", "--engine", "rllib", "--num-env-runners", "1", "--detector", "oracle",
                 "--timesteps", "200", "--n-steps", "32", "--frames", "8", "--scenes", "1", "--out", str(out)]) == 0
    assert "256/200 agent steps" in capsys.readouterr().out  # one update: 32 steps of 4 agents, twice
    policy = load_pretrained_policy(str(out / "policy.pt"))
    env = CoopPerceptionEnv(**CONFIG)
    observations, _ = env.reset(seed=3)
    while env.agents:
        actions = {agent: policy.act(observations[agent]) for agent in env.agents}
        assert all(env.action_space(agent).contains(a) for agent, a in actions.items())
        observations, *_ = env.step(actions)
    assert main(["evaluate", "--policy", str(out / "policy.pt"), "--detector", "oracle", "--episodes", "1",
                 "--frames", "3"]) == 0
    assert "policy.pt | cv2x-7.2 |" in capsys.readouterr().out
    assert any((out / "tensorboard").rglob("events.out.tfevents.*"))


@pytest.mark.parametrize("arguments, message", [
    (["--address", "head:6379"], "--address is for --engine rllib (RLlib on Ray)"),
    (["--num-env-runners", "2"], "--num-env-runners is for --engine rllib (RLlib on Ray)"),
    (["--engine", "rllib", "--num-env-runners", "-1"], "--num-env-runners must be at least 0"),
], ids=["address", "runners", "negative-runners"])
def test_engine_options_are_refused_with_the_other_engine(tmp_path, arguments, message, capsys):
    with pytest.raises(SystemExit):
        main(["train-policy", "--out", str(tmp_path), *arguments])
    assert message in capsys.readouterr().err


def test_rllib_missing_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray.rllib", None)
    with pytest.raises(SystemExit, match=r"needs ray.rllib: pip install 'coopenv\[rllib\]'"):
        main(["train-policy", "--engine", "rllib", "--out", str(tmp_path), "--detector", "oracle"])
    assert not (tmp_path / "policy.pt").exists()


def test_more_env_runners_than_cpus_are_refused_instead_of_waiting_forever(tmp_path, ray):
    runners = int(ray.cluster_resources()["CPU"]) + 1
    with pytest.raises(SystemExit, match=f"{runners} env runners need a CPU each and Ray has {runners - 1}"):
        main(["train-policy", "--engine", "rllib", "--num-env-runners", str(runners), "--out", str(tmp_path),
              "--detector", "oracle"])
