import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_cooperative_detection_example_finds_the_objects():
    """The shipped detector finds most of the objects of both frames: AP well above an untrained model's 0."""
    result = subprocess.run([sys.executable, str(ROOT / "examples" / "cooperative_detection.py"), "--frames", "2"],
                            capture_output=True, text=True, timeout=300, check=True, cwd=ROOT)
    found = [int(n) for n in re.findall(r"^frame \d+: (\d+) detections", result.stdout, re.MULTILINE)]
    assert len(found) == 2 and min(found) > 0, result.stdout
    ap = {(name, iou): float(value) for name, iou, value in
          re.findall(r"^\| (\w+) \| ([\d.]+) \| ([\d.]+) \|$", result.stdout, re.MULTILINE)}
    assert ap[("vehicle", "0.5")] >= 50 and ap[("pedestrian", "0.1")] >= 50, result.stdout


def run(script, *args):
    return subprocess.run([sys.executable, str(ROOT / "examples" / script), *args], capture_output=True, text=True,
                          timeout=600, check=True, cwd=ROOT)


def test_quickstart_runs():
    out = run("quickstart.py", "--steps", "3").stdout
    assert "gymnasium:" in out and "pettingzoo:" in out


def test_train_ppo_runs(tmp_path):
    out = run("train_ppo.py", "--timesteps", "512", "--episodes", "1", "--frames", "8", "--out", str(tmp_path)).stdout
    assert "| ppo |" in out and (tmp_path / "policy.pt").exists()


def test_ap_vs_bandwidth_runs(tmp_path):
    out = run("ap_vs_bandwidth.py", "--episodes", "1", "--frames", "5", "--out", str(tmp_path)).stdout
    assert "| knapsack | dsrc-27 |" in out and (tmp_path / "pareto.png").exists()


def test_train_mappo_torchrl_runs(tmp_path):
    pytest.importorskip("torchrl")
    out = run("train_mappo_torchrl.py", "--total-frames", "64", "--frames-per-batch", "32", "--episodes", "1",
              "--frames", "8", "--out", str(tmp_path)).stdout
    assert "frames     64: mean reward" in out and "| mappo |" in out and (tmp_path / "actor.pt").exists()
