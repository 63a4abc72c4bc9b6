"""examples/own_env_tutorial.py runs as a user would run it, at its --tiny scale."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")  # the tutorial's figures (the "sota" extra)

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "own_env_tutorial.py"
FIGURES = ("curation_returns.png", "compression.png", "latent_search.png")
NUMBER = r"-?[\d.]+"


def _run_tiny(tmp_path: Path, name: str) -> tuple[str, Path, Path, Path]:
    """Run the tutorial with --tiny from an empty dir, the system temp dir another empty one."""
    cwd, temp, out_dir = tmp_path / f"{name}_cwd", tmp_path / f"{name}_tmp", tmp_path / name
    cwd.mkdir()
    temp.mkdir()
    env = {**os.environ, "TMPDIR": str(temp), "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--tiny", "--out-dir", str(out_dir)],
        capture_output=True,
        text=True,
        timeout=1800,  # a guard against a hang only: a loaded machine may take minutes
        env=env,
        cwd=cwd,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    return out.stdout, out_dir, cwd, temp


def _table(stdout: str) -> list[str]:
    """The printed result rows, without the timings (which differ from run to run)."""
    lines = stdout[stdout.index("\nstage ") : stdout.index("\nfigures in ")].splitlines()
    return [line for line in lines if line.strip() and not line.startswith("time ")]


def test_own_env_tutorial_runs_all_stages_writes_figures_and_leaves_nothing(tmp_path):
    stdout, out_dir, cwd, temp = _run_tiny(tmp_path, "first")

    # the user's own env and its three tasks, through the three stages
    assert re.search(r"TutorialHalfCheetah50-v5: 17-dim observations, 6-dim actions", stdout)
    assert re.search(r"^curation\s+policies kept \(OPC, APC\)\s+10 of 40$", stdout, re.M)
    for task in ("forward", "backward", "upright"):
        row = rf"^curation\s+mean {task} return: all / OPC / APC\s+{NUMBER} / {NUMBER} / {NUMBER}$"
        assert re.search(row, stdout, re.M), stdout
    # forward and backward are the same velocity with opposite signs, on the same trajectories
    fwd = re.search(rf"mean forward return: all / OPC / APC\s+({NUMBER}) / ", stdout).group(1)
    bwd = re.search(rf"mean backward return: all / OPC / APC\s+({NUMBER}) / ", stdout).group(1)
    assert float(fwd) == pytest.approx(-float(bwd), abs=0.11), stdout
    assert re.search(rf"rollout KL fwd: untrained -> trained\s+{NUMBER} -> {NUMBER}$", stdout, re.M)
    assert re.search(
        rf"warm start best -> PGPE best generation\s+{NUMBER} -> {NUMBER}$", stdout, re.M
    )
    for stage in ("curation", "compression", "latent search"):
        assert re.search(rf"^time\s+{stage} \(s\)\s+{NUMBER}$", stdout, re.M), stdout

    # the figures a user looks at, as PNG files
    for figure in FIGURES:
        data = (out_dir / figure).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, figure
    assert sorted(p.name for p in out_dir.iterdir()) == sorted(FIGURES)
    assert f"figures in {out_dir}: " + ", ".join(FIGURES) in stdout

    # no leftovers: the temporary stores are removed, MuJoCo writes no MUJOCO_LOG.TXT
    # (`import torchrl` makes torch's empty inductor cache dir, torchinductor_<user>, in TMPDIR)
    left = [p for p in temp.iterdir() if not (p.name.startswith("torchinductor_") and p.is_dir())]
    assert not left and all(p.is_dir() for p in temp.rglob("*")), sorted(temp.rglob("*"))
    assert not list(cwd.iterdir()), list(cwd.iterdir())

    # everything is seeded: a second run prints the same results
    again, *_ = _run_tiny(tmp_path, "second")
    assert _table(again) == _table(stdout)
