"""The README's main command on a fresh clone, as a newcomer runs it with output to a file.

It leaves the clone's ``git status`` clean (committed results are written only with
``refresh_results=true``) and the home directory empty (wandb's and the package's files go
under the work dir; matplotlib's font cache, shared by every matplotlib program, is pointed
elsewhere by ``MPLCONFIGDIR``), prints a progress line for every stage although no terminal
is attached, and ends with the three-line summary. About 2-5 minutes.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROGRESS = ("collecting mountain_car", "fitting GMMs", "scoring", "compression", "pgpe")


def _main_command() -> list[str]:
    """The quickstart's run, the last command of the README's first bash block."""
    block = re.search(r"^```bash\n(.*?)^```$", (ROOT / "README.md").read_text(), re.M | re.S)
    run = block.group(1).strip().split(" && ")[-1].split()
    assert run[0] == ".venv/bin/python", run  # this interpreter stands in for the clone's venv
    return [sys.executable, *run[1:]]


@pytest.mark.skipif(
    shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs a git checkout"
)
def test_the_main_command_on_a_fresh_clone(tmp_path) -> None:
    clone, home = tmp_path / "clone", tmp_path / "home"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    home.mkdir()
    env = {
        **os.environ,
        "HOME": str(home),
        "MPLCONFIGDIR": str(tmp_path / "matplotlib"),
        "PYTHONPATH": str(clone),  # the clone's package, not this checkout's editable install
        "WANDB_MODE": "offline",
    }
    out = subprocess.run(
        _main_command(), cwd=clone, env=env, capture_output=True, text=True, timeout=1200
    )
    assert out.returncode == 0, out.stderr[-4000:]
    status = subprocess.run(
        ["git", "status", "--porcelain"], cwd=clone, capture_output=True, text=True, check=True
    )
    assert status.stdout == ""  # no tracked file changed, nothing new outside ignored runs/
    assert list(home.iterdir()) == []
    for label in PROGRESS:  # without a terminal: plain lines, the last at the end
        line = rf"^\[{re.escape(label)}\] ([\d,]+) / \1 \w+"
        assert re.search(line, out.stderr, re.M), (label, out.stderr[-2000:])
    assert "\r" not in out.stderr
    last = out.stdout.strip().splitlines()[-3:]
    assert [line.split()[0] for line in last] == ["[summary]"] * 3, last
    assert last[-1].startswith("[summary] healthy: "), last
