"""Policy files from strangers: bounded before torch reads them, refused with NaN weights, and refused (naming the
file) in an environment whose request levels or partner slots are not the ones they were trained for."""

import os
import threading
import zipfile
from pathlib import Path

import pytest
import torch

SHIPPED_POLICY = Path(__file__).resolve().parents[2] / "policies" / "weights" / "ppo-lite-wide-sada-gate.pt"
SMALL_RUN = {"detector": "oracle", "episodes": 1, "max_cycles": 2}


def shipped(**changes) -> dict:
    """The shipped policy file's contents with ``changes``."""
    return {**torch.load(SHIPPED_POLICY, weights_only=True), **changes}


def policy_for(path: Path, partners: int) -> Path:
    """A freshly initialised policy file for ``partners`` partner slots (the default environment has 3)."""
    from stable_baselines3.common.policies import ActorCriticPolicy

    from policies.sb3 import _spaces, save_weights

    config = {"partners": partners, "levels": (0.005, 0.02, 0.1), "action_mode": "levels", "observation": "flat"}
    observation, action = _spaces({**config, "bev_size": 32})
    network = ActorCriticPolicy(observation, action, lambda _: 0.0, net_arch=[8])
    save_weights(path, config, network.state_dict(), {"pi": [8], "vf": [8]})
    return path


def test_a_compressed_policy_file_is_refused_before_torch_inflates_it(tmp_path, monkeypatch):
    import perception.models.checkpoint
    from policies.sb3 import load_policy

    target = zipfile.ZipFile(tmp_path / "p.pt", "w", zipfile.ZIP_DEFLATED)
    with zipfile.ZipFile(SHIPPED_POLICY) as archive, target as out:
        for info in archive.infolist():
            out.writestr(info.filename, archive.read(info))
    monkeypatch.setattr(perception.models.checkpoint.torch, "load", lambda *a, **k: pytest.fail("torch.load ran"))
    with pytest.raises(ValueError, match="p.pt: not a valid policy file for this project: .*compressed"):
        load_policy(tmp_path / "p.pt")


def test_a_policy_file_over_its_bound_is_refused_before_it_is_read(tmp_path, monkeypatch):
    import perception.models.checkpoint
    import policies.sb3
    from policies.sb3 import load_policy

    assert policies.sb3.MAX_POLICY_BYTES < perception.models.checkpoint.MAX_DETECTOR_BYTES
    monkeypatch.setattr(policies.sb3, "MAX_POLICY_BYTES", 1000)
    monkeypatch.setattr(perception.models.checkpoint.torch, "load", lambda *a, **k: pytest.fail("torch.load ran"))
    with pytest.raises(ValueError,
                       match=r"ppo-lite-wide-sada-gate.pt: not a valid policy file .*more than the 1000 bytes"):
        load_policy(SHIPPED_POLICY)


def test_a_fifo_given_as_a_policy_file_is_refused_instead_of_waited_on(tmp_path):
    from policies.sb3 import load_policy

    fifo = tmp_path / "pipe.pt"
    os.mkfifo(fifo)
    outcome = []

    def load():
        try:
            load_policy(fifo)
        except Exception as error:
            outcome.append(error)

    reader = threading.Thread(target=load, daemon=True)
    reader.start()
    reader.join(5)
    if reader.is_alive():  # the old code blocks in open(): give it an end of file so the thread finishes
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        reader.join(5)
        pytest.fail("load_policy waited on a FIFO")
    assert isinstance(outcome[0], ValueError) and "pipe.pt: not a valid policy file" in str(outcome[0])
    assert "not a regular file" in str(outcome[0])


def test_a_policy_file_with_nan_weights_is_refused_at_load(tmp_path):
    from policies.sb3 import load_policy

    saved = shipped()
    name = next(k for k, v in saved["state_dict"].items() if v.is_floating_point())
    saved["state_dict"][name].view(-1)[0] = float("nan")
    torch.save(saved, tmp_path / "p.pt")
    with pytest.raises(ValueError, match=f"p.pt: not a valid policy file for this project: .*{name}.*NaN"):
        load_policy(tmp_path / "p.pt")


def test_a_policy_for_other_levels_is_refused_before_the_first_step(tmp_path, monkeypatch):
    from coopenv.coop_perception import CoopPerceptionEnv
    from policies.compare import evaluate
    from policies.sb3 import load_policy

    torch.save(shipped(levels=[0.01, 0.05, 0.2]), tmp_path / "other-levels.pt")  # the same action space
    policy = load_policy(tmp_path / "other-levels.pt")
    monkeypatch.setattr(CoopPerceptionEnv, "step", lambda *a, **k: pytest.fail("the policy acted"))
    with pytest.raises(ValueError, match=r"other-levels.pt: .*levels \(0.01, 0.05, 0.2\) .* \(0.005, 0.02, 0.1\)"):
        evaluate(policy, **SMALL_RUN)


def test_a_policy_for_other_partner_slots_is_refused_naming_the_file(tmp_path):
    from policies.compare import evaluate
    from policies.sb3 import load_policy

    policy = load_policy(policy_for(tmp_path / "two.pt", partners=2))
    with pytest.raises(ValueError, match=r"two.pt: .*partners 2 .* 3"):
        evaluate(policy, **SMALL_RUN)


def test_the_evaluate_command_names_a_policy_file_of_other_levels(tmp_path):
    from policies.cli import main

    torch.save(shipped(levels=[0.01, 0.05, 0.2]), tmp_path / "other-levels.pt")
    with pytest.raises(SystemExit, match=r"other-levels.pt: .*levels"):
        main(["evaluate", "--policy", str(tmp_path / "other-levels.pt"), "--detector", "oracle", "--episodes", "1",
              "--frames", "2"])


def test_the_shipped_policy_binds_to_the_default_environment():
    from coopenv.coop_perception import CoopPerceptionEnv
    from policies.pretrained import load_pretrained_policy

    load_pretrained_policy("ppo-lite-wide-sada-gate").check_env(CoopPerceptionEnv(detector="oracle"))


def test_training_checkpoints_are_written_atomically(tmp_path, monkeypatch):
    """A run killed while SB3 writes a checkpoint leaves no truncated zip where a resumed run would look."""
    from stable_baselines3 import PPO

    from policies.sb3 import train

    def killed_while_saving(self, path, *args, **kwargs):
        if isinstance(path, str | os.PathLike):
            Path(path).write_bytes(b"PK\x03\x04")
        else:
            path.write(b"PK\x03\x04")
        raise KeyboardInterrupt

    monkeypatch.setattr(PPO, "save", killed_while_saving)
    with pytest.raises(KeyboardInterrupt):
        train("ppo", total_timesteps=16, env_config={"detector": "oracle", "max_cycles": 4}, log_dir=tmp_path,
              checkpoint_every=1, progress_bar=False, algo_kwargs={"n_steps": 4, "batch_size": 4})
    assert list((tmp_path / "checkpoints").glob("*.zip")) == []


@pytest.mark.parametrize("content", [b"", SHIPPED_POLICY.read_bytes()[:5000]], ids=["empty", "truncated"])
def test_going_on_from_an_empty_or_truncated_policy_file_is_named(tmp_path, content):
    from policies.cli import main

    (tmp_path / "policy.pt").write_bytes(content)
    with pytest.raises(SystemExit, match="--init: .*policy.pt: not a valid policy file for this project"):
        main(["train-policy", "--out", str(tmp_path / "run"), "--detector", "oracle", "--init",
              str(tmp_path / "policy.pt"), "--timesteps", "8"])
