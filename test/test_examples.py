"""The example scripts run as a user would run them."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_example(name: str, *args: str) -> str:
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / name), *args],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    return out.stdout


def test_collect_population_summarises_every_task():
    stdout = run_example("collect_population.py", "--env", "reacher", "--num-policies", "50")
    assert "stored 50 trajectories" in stdout
    for task in ("speed", "clockwise", "c-clockwise", "radial"):
        assert re.search(rf"^{task}\s", stdout, re.M), stdout


def test_occupancy_kl_custom_loop_reduces_held_out_loss():
    stdout = run_example("occupancy_kl_custom_loop.py", "--iterations", "20")
    match = re.search(
        r"held-out occupancy KL: ([\d.e+-]+) before training, ([\d.e+-]+) after", stdout
    )
    assert match, stdout
    before, after = map(float, match.groups())
    assert after < before
