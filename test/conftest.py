import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

if "PYTEST_XDIST_WORKER" in os.environ:
    # `pytest -n auto` runs one worker process per core: one torch thread each, and the
    # scripts the tests start inherit it (two threads on a busy core were 2-10x slower).
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"


@pytest.fixture(autouse=True)
def seeded_global_rng():
    """Seed torch's global RNG per test: results must not depend on which tests ran before."""
    torch.manual_seed(0)


@pytest.fixture
def run_python():
    """Run a repository script (path relative to the repo root) as a user would; return stdout."""

    def run(script: str, *args: str) -> str:
        out = _run(script, *args)
        assert out.returncode == 0, out.stderr[-4000:]
        return out.stdout

    return run


@pytest.fixture
def refused_python():
    """Run a repository script that must fail (path relative to the repo root); return stderr."""

    def run(script: str, *args: str) -> str:
        out = _run(script, *args)
        assert out.returncode != 0, out.stdout[-4000:]
        return out.stderr

    return run


def _run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / script), *args], capture_output=True, text=True, timeout=600
    )
