"""The example scripts run as a user would run them."""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str, tmp: Path) -> str:
    """Run an example with the system temp dir at ``tmp``; return its stdout."""
    env = {**os.environ, "TMPDIR": str(tmp)}
    out = subprocess.run(
        [sys.executable, str(ROOT / script), *args],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    assert "[INFO]" not in out.stdout + out.stderr  # TorchRL's INFO lines stay off the output
    return out.stdout


def test_collect_population_summarizes_every_task_and_leaves_nothing(tmp_path):
    temp = tmp_path / "tmp"
    temp.mkdir()
    stdout = _run(
        "examples/collect_population.py", "--env", "reacher", "--num-policies", "50", tmp=temp
    )
    assert "stored 50 trajectories in a temporary directory" in stdout
    assert re.search(r"[\d,]+ env steps in [\d.]+ s", stdout), stdout
    for task in ("speed", "clockwise", "c-clockwise", "radial"):
        assert re.search(rf"^{task}\s", stdout, re.M), stdout
    assert not list(temp.glob("opc_*"))  # the temporary store is gone


def test_collect_population_resumed_reports_no_rate_for_skipped_work(tmp_path):
    args = ["--env", "mountain_car", "--num-policies", "20", "--storage-dir", str(tmp_path / "s")]
    _run("examples/collect_population.py", *args, tmp=tmp_path)
    again = _run("examples/collect_population.py", *args, tmp=tmp_path)
    assert "nothing left to collect: read from the store" in again
    assert "/s)" not in again


def test_occupancy_kl_custom_loop_beats_the_untrained_autoencoder(tmp_path):
    stdout = _run("examples/occupancy_kl_custom_loop.py", "--iterations", "30", tmp=tmp_path)
    assert not list(tmp_path.glob("opc_*"))  # its store and the yardstick's rollouts are gone
    match = re.search(r"KL fwd .*: ([\d.e+-]+) untrained, ([\d.e+-]+) after", stdout)
    assert match, stdout
    before, after = map(float, match.groups())
    assert after < before - 0.5, stdout
    assert "mean action error" in stdout and "log-std at bound" in stdout
