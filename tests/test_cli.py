import subprocess
import sys
from pathlib import Path

from coopenv.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_demo_prints_an_ap_table(capsys):
    assert main(["demo", "--frames", "20"]) == 0
    out = capsys.readouterr().out
    assert "| detector |" in out and "shared views" in out
    rows = [line for line in out.splitlines() if line.startswith("| occluded") or line.startswith("| shared")]
    ap_at_05 = [float(row.split("|")[5]) for row in rows]
    assert ap_at_05[0] < ap_at_05[1]  # better detectors score higher


def test_demo_rejects_bad_frames(capsys):
    import pytest

    with pytest.raises(SystemExit):
        main(["demo", "--frames", "0"])
    assert "--frames" in capsys.readouterr().err


def test_boxes_benchmark_runs_small():
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "boxes.py"), "--scale", "0.02",
                             "--repeats", "1"], capture_output=True, text=True, timeout=300, check=True)
    assert "| bev_iou" in result.stdout and "DIFFERENT" not in result.stdout
