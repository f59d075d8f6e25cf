import subprocess
import sys
from pathlib import Path

import pytest
import torch

from policies.cli import main

ROOT = Path(__file__).resolve().parents[2]


def test_demo_runs_and_writes_its_results(tmp_path, capsys):
    assert main(["demo", "--detector", "oracle", "--no-policy", "--episodes", "1", "--frames", "3",
                 "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| knapsack | cv2x-7.2 |" in out and "| none | dsrc-27 |" in out
    assert {p.name for p in tmp_path.iterdir()} == {"results.csv", "results.md", "pareto.png", "episode.gif"}
    import imageio.v3 as iio

    assert len(list(iio.imiter(tmp_path / "episode.gif"))) == 3  # the episode's three frames


def test_evaluate_and_train_policy(tmp_path, capsys):
    assert main(["evaluate", "--policy", "where2comm", "--budget", "dsrc-3.6", "40000", "--detector", "oracle",
                 "--episodes", "1", "--frames", "3", "--csv", str(tmp_path / "e.csv")]) == 0
    out = capsys.readouterr().out
    assert "| where2comm | dsrc-3.6 |" in out and "| where2comm | 40000 |" in out
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert main(["train-policy", "--out", str(tmp_path / "ppo"), "--timesteps", "64", "--frames", "4",
                     "--scenes", "1", "--envs", "1", "--detector", "oracle"]) == 0
        assert torch.get_num_threads() == 1  # the default --threads
    finally:
        torch.set_num_threads(threads)
    assert (tmp_path / "ppo" / "policy.pt").exists()
    assert main(["evaluate", "--policy", str(tmp_path / "ppo" / "policy.pt"), "--detector", "oracle",
                 "--episodes", "1", "--frames", "3"]) == 0
    capsys.readouterr()
    # Every baseline and the trained policy in one table; then training goes on from that policy.
    assert main(["evaluate", "--all", "--policy", str(tmp_path / "ppo" / "policy.pt"), "--detector", "oracle",
                 "--episodes", "1", "--frames", "2"]) == 0
    out = capsys.readouterr().out
    assert "| knapsack | cv2x-7.2 |" in out and f"| {tmp_path / 'ppo' / 'policy.pt'} | cv2x-7.2 |" in out
    assert main(["train-policy", "--out", str(tmp_path / "more"), "--timesteps", "64", "--frames", "4",
                 "--scenes", "1", "--envs", "1", "--detector", "oracle",
                 "--init", str(tmp_path / "ppo" / "policy.pt")]) == 0
    with pytest.raises(SystemExit, match="--init"):
        main(["train-policy", "--out", str(tmp_path / "x"), "--detector", "oracle", "--init", "no-such-policy"])
    with pytest.raises(SystemExit, match="--init or --imitate, not both"):
        main(["train-policy", "--out", str(tmp_path / "x"), "--detector", "oracle", "--imitate", "where2comm",
              "--init", str(tmp_path / "ppo" / "policy.pt")])
    assert not (tmp_path / "x").exists()


def test_evaluate_runs_the_clairvoyant_bound_only_when_asked(capsys):
    base = ["evaluate", "--budget", "dsrc-3.6", "--detector", "oracle", "--episodes", "1", "--frames", "2"]
    assert main([*base, "--all"]) == 0
    out = capsys.readouterr().out
    assert "| knapsack | dsrc-3.6 |" in out and "clairvoyant" not in out
    assert main([*base, "--all", "--clairvoyant"]) == 0
    out = capsys.readouterr().out
    assert "| knapsack | dsrc-3.6 |" in out and "| clairvoyant | dsrc-3.6 |" in out
    assert main([*base, "--policy", "clairvoyant"]) == 0
    out = capsys.readouterr().out
    assert "| clairvoyant | dsrc-3.6 |" in out and "knapsack" not in out


@pytest.mark.parametrize("arguments, message", [
    (["demo", "--frames", "0"], "--frames"),
    (["evaluate", "--episodes", "0"], "--episodes"),
    (["coop-synth", "--out", "x", "--splits", "nope"], "unknown splits"),
    (["train-policy", "--out", "x", "--engine", "rllib", "--init", "ppo-lite-wide-sada-gate"], "--init"),
    (["train-policy", "--out", "x", "--threads", "0"], "--threads"),
    (["train-policy", "--out", "x", "--engine", "rllib", "--threads", "2"], "--threads is for the sb3 engine"),
    (["train-policy", "--out", "x", "--processes", "0"], "--processes"),
    (["train-policy", "--out", "x", "--engine", "rllib", "--processes", "2"], "--processes is for the sb3 engine"),
    (["train-policy", "--out", "x", "--engine", "rllib", "--imitate", "where2comm"], "--imitate is for the sb3"),
    (["train-policy", "--out", "x", "--imitate", "no-such-baseline"], "--imitate: invalid choice"),
])
def test_bad_arguments(arguments, message, capsys):
    with pytest.raises(SystemExit):
        main(arguments)
    assert message in capsys.readouterr().err


def test_train_policy_refuses_more_processes_than_copies(tmp_path):
    with pytest.raises(SystemExit, match=r"--processes \(3\) cannot exceed the environment copies \(2; --envs\)"):
        main(["train-policy", "--out", str(tmp_path / "p"), "--detector", "oracle", "--budget", "cv2x-7.2",
              "--processes", "3"])
    assert not (tmp_path / "p").exists()


def test_boxes_benchmark_runs_small():
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "boxes.py"), "--scale", "0.02",
                             "--repeats", "1"], capture_output=True, text=True, timeout=300, check=True)
    assert "| bev_iou" in result.stdout and "DIFFERENT" not in result.stdout


def test_coop_synth_exports_what_its_command_lines_say(tmp_path, monkeypatch, capsys):
    import argparse
    import json

    import coopenv.export
    from coopenv import cli
    from coopenv.coop_synth import SPLITS, generate

    parser = argparse.ArgumentParser()
    cli.add_commands(parser.add_subparsers(dest="command", required=True))
    for split, parts in SPLITS.items():
        for part in parts:
            parsed = cli.export_arguments(parser.parse_args(part.argv(tmp_path / split)))
            # The same values, types and key order (the manifest records env_config as the command line has it).
            assert json.dumps(parsed) == json.dumps(part.export_arguments(tmp_path / split))
    calls = []
    monkeypatch.setattr(coopenv.export, "export_scenes", lambda **kwargs: calls.append(kwargs))
    generate(tmp_path, ["heldout"])
    assert calls == [SPLITS["heldout"][0].export_arguments(tmp_path / "heldout")]
    assert "coop-synth heldout: coopenv export --scenario roundabout" in capsys.readouterr().out


@pytest.mark.parametrize("option, value", [("--gamma", "nan"), ("--gamma", "1.5"), ("--gamma", "-0.1"),
                                           ("--learning-rate", "0"), ("--learning-rate", "inf"),
                                           ("--learning-rate", "nan"), ("--ent-coef", "nan"), ("--ent-coef", "-1"),
                                           ("--n-steps", "0")])
def test_train_policy_refuses_non_finite_or_out_of_range_numbers(tmp_path, option, value, capsys):
    with pytest.raises(SystemExit):
        main(["train-policy", "--out", str(tmp_path / "p"), "--detector", "oracle", option, value])
    assert f"argument {option}" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()  # refused by the parser, before any training starts


def test_the_channel_flags_reach_the_environments_keywords():
    import argparse

    from policies.cli import _channel_arguments, _channel_config

    parser = argparse.ArgumentParser()
    _channel_arguments(parser)
    assert _channel_config(parser.parse_args([])) == {
        "shared_channel": True, "memory": 2, "box_compensation": True, "late_merge": "own-first",
        "box_alignment": True, "map_compensation": "auto"}
    flags = ["--per-receiver", "--memory", "0", "--no-box-compensation", "--late-merge", "score",
             "--no-box-alignment", "--map-compensation", "object-motion"]
    assert _channel_config(parser.parse_args(flags)) == {
        "shared_channel": False, "memory": 0, "box_compensation": False, "late_merge": "score",
        "box_alignment": False, "map_compensation": "object-motion"}
    with pytest.raises(SystemExit):
        parser.parse_args(["--memory", "11"])


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_render_episode_writes_a_video_with_one_picture_per_step(tmp_path, suffix, capsys):
    import imageio.v3 as iio

    out = tmp_path / f"episode{suffix}"
    assert main(["render-episode", "--policy", "where2comm", "--detector", "oracle", "--frames", "4",
                 "--out", str(out)]) == 0
    pictures = list(iio.imiter(out, plugin="FFMPEG" if suffix == ".mp4" else None))
    assert len(pictures) == 4 and pictures[0].ndim == 3 and pictures[0].shape[2] == 3
    assert pictures[0].std() > 0  # a drawn picture, not a blank one
    assert "4 frames" in capsys.readouterr().out


def test_render_episode_refuses_a_bad_path_before_running_anything(tmp_path):
    with pytest.raises(SystemExit, match="--out must end in .mp4 or .gif"):
        main(["render-episode", "--detector", "oracle", "--out", str(tmp_path / "episode.avi")])
    with pytest.raises(SystemExit, match="--fps must be positive"):
        main(["render-episode", "--detector", "oracle", "--fps", "0", "--out", str(tmp_path / "e.gif")])
    assert not list(tmp_path.iterdir())
