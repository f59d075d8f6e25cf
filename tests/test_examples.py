import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_cooperative_detection_example_runs():
    result = subprocess.run([sys.executable, str(ROOT / "examples" / "cooperative_detection.py"), "--frames", "2"],
                            capture_output=True, text=True, timeout=300, check=True, cwd=ROOT)
    assert "frame 1:" in result.stdout and "| vehicle | 0.5 |" in result.stdout
