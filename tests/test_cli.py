import subprocess
import sys
from pathlib import Path

import pytest

from policies.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_demo_runs_and_writes_its_results(tmp_path, capsys):
    assert main(["demo", "--detector", "oracle", "--no-policy", "--episodes", "1", "--frames", "3",
                 "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| knapsack | cv2x-7.2 |" in out and "| none | dsrc-27 |" in out
    assert {p.name for p in tmp_path.iterdir()} == {"results.csv", "results.md", "pareto.png"}


def test_evaluate_and_train_policy(tmp_path, capsys):
    assert main(["evaluate", "--policy", "where2comm", "--budget", "dsrc-3.6", "40000", "--detector", "oracle",
                 "--episodes", "1", "--frames", "3", "--csv", str(tmp_path / "e.csv")]) == 0
    out = capsys.readouterr().out
    assert "| where2comm | dsrc-3.6 |" in out and "| where2comm | 40000 |" in out
    assert main(["train-policy", "--out", str(tmp_path / "ppo"), "--timesteps", "64", "--frames", "4",
                 "--scenes", "1", "--envs", "1", "--detector", "oracle"]) == 0
    assert (tmp_path / "ppo" / "policy.pt").exists()
    assert main(["evaluate", "--policy", str(tmp_path / "ppo" / "policy.pt"), "--detector", "oracle",
                 "--episodes", "1", "--frames", "3"]) == 0


@pytest.mark.parametrize("arguments, message", [
    (["demo", "--frames", "0"], "--frames"),
    (["evaluate", "--episodes", "0"], "--episodes"),
    (["coop-synth", "--out", "x", "--splits", "nope"], "unknown splits"),
])
def test_bad_arguments(arguments, message, capsys):
    with pytest.raises(SystemExit):
        main(arguments)
    assert message in capsys.readouterr().err


def test_boxes_benchmark_runs_small():
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "boxes.py"), "--scale", "0.02",
                             "--repeats", "1"], capture_output=True, text=True, timeout=300, check=True)
    assert "| bev_iou" in result.stdout and "DIFFERENT" not in result.stdout
