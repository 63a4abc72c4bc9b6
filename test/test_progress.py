"""Every stage says how far it is: a labelled bar on a terminal, plain lines in a log file.

pytest's stderr is no terminal, as a log file's: each stage prints ``[label] done / total
unit, elapsed, ETA`` lines there (at least the last one). On a terminal
(``interactive`` patched) each draws a tqdm bar that names what it counts.
"""

from __future__ import annotations

import re

import pytest
import torch

from torchrl_opc import baselines
from torchrl_opc._progress import ProgressLines, progress_bar
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import occupancy_uniqueness
from torchrl_opc.modules import PolicyPopulation, PolicySpec

LINE = r"^\[{label}\] {done} / {done} {unit}, \d+:\d\d elapsed, ETA 0:00"


def _final_line(err: str, label: str, done: str, unit: str) -> bool:
    return (
        re.search(LINE.format(label=re.escape(label), done=done, unit=unit), err, re.M) is not None
    )


def _on_a_terminal(monkeypatch) -> None:
    monkeypatch.setattr("torchrl_opc._progress.interactive", lambda: True)
    monkeypatch.setattr(baselines, "interactive", lambda: True)  # TorchRL's own bar


def test_lines_at_the_interval_and_at_the_end(capsys) -> None:
    lines = ProgressLines("stage", 10, unit="items", interval=3600.0)
    for _ in range(9):
        lines.update()
    assert capsys.readouterr().err == ""  # within the interval, before the end: quiet
    lines.set_postfix(loss="1.5")
    lines.update()
    err = capsys.readouterr().err
    assert _final_line(err, "stage", "10", "items") and err.rstrip().endswith(", loss=1.5")
    with progress_bar("quiet", 3, unit="items", enabled=False) as bar:
        bar.update(3)
    assert capsys.readouterr().err == ""


def test_collection_and_scoring_report_progress(tmp_path, capsys, monkeypatch) -> None:
    spec = PolicySpec.for_env("mountain_car")
    population = PolicyPopulation.uniform(spec, 6, generator=torch.Generator().manual_seed(0))
    store = PolicyPopulationCollector(
        "mountain_car",
        population,
        trajectories_per_policy=1,
        policies_per_chunk=3,
        storage_dir=tmp_path / "store",
    ).collect()
    occupancy_uniqueness(store, reference=4, num_particles=16, entropy_particles=16, progress=True)
    err = capsys.readouterr().err
    assert _final_line(err, "collecting mountain_car", "6", "policies"), err
    assert _final_line(err, "fitting GMMs", "6", "policies"), err
    assert _final_line(err, "scoring", "6", "policies"), err
    assert "\r" not in err
    _on_a_terminal(monkeypatch)
    occupancy_uniqueness(store, reference=4, num_particles=16, entropy_particles=16, progress=True)
    err = capsys.readouterr().err
    assert "fitting GMMs" in err and "scoring" in err and "6/6" in err and "policies" in err


@pytest.mark.parametrize("terminal", [False, True])
def test_baseline_training_reports_its_env_steps(terminal, capsys, monkeypatch) -> None:
    if terminal:
        _on_a_terminal(monkeypatch)
    trainer = baselines.make_baseline_trainer(
        "td3",
        "mountain_car",
        "standard",
        total_frames=64,
        frames_per_batch=32,
        optim_steps_per_batch=1,
        init_random_frames=32,
        batch_size=16,
        critic_cells=8,
        eval_interval=100,
    )
    trainer.train()
    err = capsys.readouterr().err
    if terminal:  # TorchRL's bar, labelled and counting env steps
        assert "td3 mountain_car standard" in err and "64/64" in err and "env steps" in err
    else:
        assert _final_line(err, "td3 mountain_car standard", "64", "env steps"), err
