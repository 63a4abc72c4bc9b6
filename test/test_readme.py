"""The README's code runs as written."""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _python_blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```$", (ROOT / "README.md").read_text(), re.M | re.S)


def _custom_loop() -> str:
    """The README's custom-loop snippet: the block with the occupancy loss and a collector."""
    blocks = [b for b in _python_blocks() if "OccupancyKLLoss(" in b and "Collector(" in b]
    assert len(blocks) == 1, f"expected one custom-loop block in README.md, found {len(blocks)}"
    return blocks[0]


def _run(code: str, tmp_path: Path, name: str) -> str:
    """Run ``code`` from an empty dir, the system temp dir another empty one; return stdout."""
    cwd, temp = tmp_path / f"{name}_cwd", tmp_path / f"{name}_tmp"
    cwd.mkdir()
    temp.mkdir()
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
        env={**os.environ, "TMPDIR": str(temp)},
    )
    assert out.returncode == 0, out.stderr[-4000:]
    # `import torchrl` makes torch's empty inductor cache dir, torchinductor_<user>, in TMPDIR
    left = [p for p in temp.iterdir() if not (p.name.startswith("torchinductor_") and p.is_dir())]
    assert not left, left
    assert [p.name for p in cwd.iterdir()] == ["runs"]  # its store, runs/my_store, only
    return out.stdout


def _loss(stdout: str) -> str:
    """The loss the snippet prints, its only line (no TorchRL INFO line: a ``TensorStorage``)."""
    match = re.fullmatch(r"occupancy KL loss after 10 mini-batches: ([\d.]+)\n", stdout)
    assert match, stdout
    return match.group(1)


def test_readme_custom_loop_runs_as_written_and_reruns_to_the_same_numbers(tmp_path):
    code = _custom_loop()
    first = _loss(_run(code, tmp_path, "first"))
    assert 800 < float(first) < 1250  # the README: 1000.8250 on its machine
    assert _loss(_run(code, tmp_path, "second")) == first  # the seeds the README names suffice
