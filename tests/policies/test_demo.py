import json

import pytest

from coopenv.lidar import LidarSimulator
from policies import pretrained
from policies.demo import BASELINES, BUDGETS, run_demo


def test_demo_writes_its_table_and_plot(tmp_path, monkeypatch):
    import coopenv.coop_perception as env_module

    original = env_module.open_source

    def small_scene(**scene):  # a cheap LiDAR keeps the test short
        return original(**{**scene, "lidar": LidarSimulator(8, 256)})

    monkeypatch.setattr(env_module, "open_source", small_scene)
    results = run_demo("oracle", policy=None, episodes=1, frames=4, out=tmp_path, progress=False)
    assert [(r.policy, r.budget) for r in results] == [(p, b) for b in BUDGETS for p in BASELINES]
    assert (tmp_path / "pareto.png").stat().st_size > 1000
    assert "| knapsack | dsrc-27 |" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "episode.gif").stat().st_size > 1000  # where2comm's first episode, without a policy


def test_shipped_policies_verify_their_checksums(tmp_path, monkeypatch):
    import coopenv
    from policies.sb3 import save_policy, train

    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path / "shipped")
    config = {"detector": "oracle", "lidar": LidarSimulator(8, 256), "max_cycles": 4}
    model = train("ppo", total_timesteps=64, env_config=config, seed=0, progress_bar=False,
                  algo_kwargs={"n_steps": 32, "batch_size": 32})
    save_policy(model, tmp_path / "p.pt", config)
    pretrained.register_policy("tiny", tmp_path / "p.pt", command="coopenv train-policy ...", label="ppo")
    assert pretrained.policy_names() == ["tiny"]
    policy = pretrained.load_pretrained_policy("tiny")
    env = coopenv.parallel_env(**config)
    observations, _ = env.reset(seed=0)
    assert env.action_space("cav0").contains(policy.act(observations["cav0"]))
    manifest = json.loads((tmp_path / "shipped" / "manifest.json").read_text())
    assert manifest["policies"]["tiny"]["command"].startswith("coopenv")
    (tmp_path / "shipped" / "tiny.pt").write_bytes(b"tampered")
    with pytest.raises(ValueError, match="sha256"):
        pretrained.load_pretrained_policy("tiny")
    with pytest.raises(ValueError, match="no shipped policy 'other'"):
        pretrained.load_pretrained_policy("other")


@pytest.mark.parametrize("text, message", [
    ('{"format": "coopenv-policies/1", "policies": {', "unreadable manifest of shipped policies"),
    ("[1, 2]", "not a manifest of shipped policies"),
    ('{"format": "coopenv-policies/1", "policies": []}', "a manifest of shipped policies maps names to entries"),
    ('{"format": "coopenv-policies/1", "policies": {"p": {"file": 5, "sha256": "00"}}}',
     "the entry of 'p' needs 'file' and 'sha256' strings"),
    ('{"format": "coopenv-policies/1", "policies": {"p": {"file": "../p.pt", "sha256": "00"}}}',
     "file '../p.pt' of 'p' is not a plain file name"),
], ids=["truncated-json", "list", "policies-list", "file-number", "file-path"])
def test_a_corrupt_policies_manifest_is_named(tmp_path, monkeypatch, text, message):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    (tmp_path / "manifest.json").write_text(text)
    with pytest.raises(ValueError, match=f"manifest.json: {message}"):
        pretrained.policy_names()
    with pytest.raises(ValueError, match="manifest.json"):
        pretrained.load_pretrained_policy("p")
