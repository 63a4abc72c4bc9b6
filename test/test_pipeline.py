"""Tests of the pipeline's stage functions that the sota tests do not reach."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_opc.modules import PolicyAutoencoder, PolicySpec
from torchrl_opc.objectives import ActionKLLoss, OccupancyKLLoss
from torchrl_opc.pipeline import compression_loss, curate

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "sota-implementations" / "pipeline" / "results"  # the quickstart's curve
TINY = (
    "curation.num_policies=200",
    "compression.trajectories_per_policy=1",
    "compression.iterations=3",
    "optimization.generations=2",
    "optimization.warm_start_codes=4",
)


def test_compression_loss_by_name() -> None:
    spec = PolicySpec.for_env("reacher")
    ae = PolicyAutoencoder(spec.num_params, 2)
    occupancy = compression_loss("occupancy_kl", ae, spec, k=7)
    assert isinstance(occupancy, OccupancyKLLoss) and occupancy.k == 7
    action = compression_loss("action_kl", ae, spec, k=7, particle_stride=4)
    assert isinstance(action, ActionKLLoss) and action.particle_stride == 4  # its states
    with pytest.raises(ValueError, match="loss must be 'occupancy_kl' or 'action_kl'"):
        compression_loss("mse", ae, spec)


def test_british_names_are_deprecated_aliases(monkeypatch) -> None:
    from torchrl_opc import pipeline

    with pytest.warns(DeprecationWarning, match="optimization=") as caught:
        with pytest.raises(ValueError, match="generations"):  # checked as optimization=
            pipeline.check_pipeline("reacher", "speed", optimisation={"generations": 0})
    assert caught[0].filename == __file__  # reported at the caller
    with pytest.raises(TypeError, match="optimization only"), pytest.warns(DeprecationWarning):
        pipeline.check_pipeline("reacher", "speed", optimization={}, optimisation={})
    monkeypatch.setattr(pipeline, "optimize", lambda *args, **kwargs: (args, kwargs))
    with pytest.warns(DeprecationWarning, match="use optimize") as caught:
        assert pipeline.optimise("reacher", "speed", seed=3) == (("reacher", "speed"), {"seed": 3})
    assert caught[0].filename == __file__


def test_curate_refuses_an_unknown_score(tmp_path) -> None:
    with pytest.raises(ValueError, match="score must be 'OPC' or 'APC'"):
        curate("mountain_car", tmp_path, num_policies=4, score="novelty", progress=False)


def test_curate_apc_keeps_the_top_fraction(tmp_path) -> None:
    curated = curate(
        "reacher", tmp_path, num_policies=40, fraction=0.1, score="APC", progress=False
    )
    assert len(curated.policy_ids) == 4
    assert curated.scores.min() >= curated.all_scores.sort(descending=True).values[3]
    again = curate("reacher", tmp_path, num_policies=40, fraction=0.1, score="APC", progress=False)
    assert again.policy_ids.tolist() == curated.policy_ids.tolist()  # loaded, not recomputed


def _run_driver(
    *overrides: str, env: dict | None = None, cwd: Path | None = None, hide_wandb: bool = False
) -> subprocess.CompletedProcess:
    script = str(ROOT / "sota-implementations/pipeline/pipeline.py")
    command = [sys.executable, script, *overrides]
    if hide_wandb:  # as if wandb were not installed
        command = [
            sys.executable,
            "-c",
            "import runpy, sys; sys.modules['wandb'] = None; sys.argv = sys.argv[1:]; "
            "runpy.run_path(sys.argv[0], run_name='__main__')",
            script,
            *overrides,
        ]
    return subprocess.run(command, capture_output=True, text=True, timeout=600, env=env, cwd=cwd)


def _digests(folder: Path) -> dict:
    import hashlib

    files = (path for path in folder.rglob("*") if path.is_file())
    return {str(path): hashlib.sha256(path.read_bytes()).hexdigest() for path in files}


def _temp_env(tmp_path: Path) -> dict:
    """The environment with an empty system temp dir of its own."""
    import os

    temp = tmp_path / "tmp"
    temp.mkdir()
    return {**os.environ, "TMPDIR": str(temp), "OMP_NUM_THREADS": "1"}


def _left_in_temp(tmp_path: Path) -> list:
    # `import torchrl` makes torch's empty inductor cache dir, torchinductor_<user>, in TMPDIR
    temp = tmp_path / "tmp"
    left = [p for p in temp.iterdir() if not (p.name.startswith("torchinductor_") and p.is_dir())]
    return left + [p for p in temp.rglob("*") if not p.is_dir()]


def test_driver_refuses_an_unknown_env_before_making_any_folder(tmp_path) -> None:
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    out = _run_driver("env=flying", cwd=cwd, env=_temp_env(tmp_path))  # work dir: the default
    assert out.returncode != 0
    assert "Unknown env name 'flying'" in out.stderr
    assert not list(cwd.iterdir())  # no runs/pipeline/flying/, hydra/ or outputs/ folder
    assert not _left_in_temp(tmp_path)


def test_driver_at_another_scale_writes_its_curve_in_its_work_dir(tmp_path) -> None:
    """Only the default configuration writes results/ beside the script; nothing outside."""
    from PIL import Image

    cwd = tmp_path / "cwd"
    cwd.mkdir()
    before = _digests(COMMITTED)
    out = _run_driver(*TINY, cwd=cwd, env=_temp_env(tmp_path))  # work dir: the default
    assert out.returncode == 0, out.stderr[-4000:]
    assert _digests(COMMITTED) == before
    work = cwd / "runs" / "pipeline" / "mountain_car"
    figure = work / "results" / "pipeline_mountain_car_standard.png"
    assert f"learning curve: {figure.relative_to(cwd)}" in out.stdout
    caption = Image.open(figure).text["Description"]  # also printed under the plot
    assert caption.startswith("Made at: seed 0; curation 200 policies, top 5% by OPC"), caption
    assert "PGPE 2 generations x 8, warm start 4 codes" in caption
    # the compression stage's verdict and latent map; output a log file can read
    assert "[2/3 compression] rollout yardstick on 10 curated policies: forward KL" in out.stdout
    assert "(untrained " in out.stdout
    assert (work / "results" / "pipeline_mountain_car_latent_map.png").stat().st_size > 10_000
    assert "\r" not in out.stdout + out.stderr  # no progress bar in a file
    assert all(line.startswith("[") for line in out.stdout.splitlines()), out.stdout
    assert [p.name for p in cwd.iterdir()] == ["runs"]  # no outputs/ or hydra/ folder
    stages = ["compression", "curation", "logs", "pgpe_standard", "results"]
    assert sorted(p.name for p in work.iterdir()) == stages  # no hydra/<timestamp>/
    assert not list(cwd.rglob(".hydra")) and not list(cwd.rglob("*.log"))
    assert not _left_in_temp(tmp_path)


def test_wandb_is_optional(tmp_path) -> None:
    """Without wandb the package and the CSV logger work; choosing wandb says what to install."""
    code = (
        "import sys; sys.modules['wandb'] = None\n"
        "import torchrl_opc, torchrl_opc.pipeline, torchrl_opc.trainers, torchrl_opc.baselines\n"
        "from torchrl_opc._loggers import check_logger_backend, script_logger\n"
        f"script_logger('csv', {str(tmp_path / 'logs')!r}, 'run').log_scalar('a', 1.0)\n"
        "try:\n"
        "    check_logger_backend('wandb')\n"
        "except ImportError as error:\n"
        "    print(error)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-4000:]
    assert "logger.backend='wandb' needs the 'wandb' package" in out.stdout
    assert 'pip install -e ".[wandb]"' in out.stdout
    assert (tmp_path / "logs" / "run" / "scalars" / "a.csv").is_file()
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    refused = _run_driver("logger.backend=wandb", cwd=cwd, hide_wandb=True)
    assert refused.returncode != 0
    assert 'pip install -e ".[wandb]"' in refused.stderr
    assert not list(cwd.iterdir())  # refused before the curation, before any folder


def test_driver_rejects_a_bad_task_before_collecting(tmp_path) -> None:
    start = time.perf_counter()
    out = _run_driver("task=flying", f"paths.work_dir={tmp_path / 'work'}")
    assert out.returncode != 0
    assert "Unknown task 'flying'" in out.stderr
    assert time.perf_counter() - start < 60  # imports only, no collection
    assert not (tmp_path / "work").exists()  # not even hydra's folder


def test_driver_refuses_a_stale_curation(tmp_path) -> None:
    work = tmp_path / "work"
    kwargs = dict(num_policies=40, fraction=0.05, score="OPC", stride=10, progress=False)
    curate("reacher", work / "curation", **kwargs)
    out = _run_driver(
        "env=reacher",
        "task=speed",
        "curation.num_policies=48",
        f"paths.work_dir={work}",
        f"paths.results_dir={tmp_path / 'results'}",
    )
    assert out.returncode != 0
    assert "num_policies: found 40, requested 48" in out.stderr
    assert "+overwrite=true" in out.stderr
    assert "[2/3 compression]" not in out.stdout
    assert not (work / "compression").exists()


def test_compress_logs_the_rollout_yardstick(tmp_path) -> None:
    from torchrl.record.loggers import CSVLogger

    from torchrl_opc.curation import CuratedDataset
    from torchrl_opc.modules import PolicyPopulation, PolicySpec
    from torchrl_opc.pipeline import compress

    pop = PolicyPopulation.uniform(
        PolicySpec.for_env("reacher"), 8, generator=torch.Generator().manual_seed(0)
    )
    curated = CuratedDataset.from_scores(pop, torch.zeros(8), [0, 1, 2, 3, 4, 5], "OPC")
    logger = CSVLogger(exp_name="ae", log_dir=str(tmp_path / "logs"))
    compress(
        "reacher",
        curated,
        tmp_path / "work",
        trajectories_per_policy=1,
        batch_size=2,
        inner_steps=1,
        k=5,
        iterations=4,
        logger=logger,
        yardstick_interval=2,
        progress=False,
    )
    rows = (tmp_path / "logs" / "ae" / "scalars" / "yardstick" / "kl_forward.csv").read_text()
    assert [row.split(",")[0] for row in rows.splitlines()] == ["2", "4"]


def test_stages_leave_the_global_rng_alone_and_a_seed_repeats_them(tmp_path) -> None:
    from torchrl_opc.pipeline import compress, optimize

    def untouched(stage):
        state = torch.get_rng_state()
        out = stage()
        assert torch.equal(torch.get_rng_state(), state), "a stage seeded or drew the global RNG"
        return out

    curated = untouched(
        lambda: curate("reacher", tmp_path / "curation", num_policies=40, fraction=0.2, score="APC")
    )
    kwargs = dict(trajectories_per_policy=1, batch_size=2, inner_steps=1, k=5, iterations=2)
    first = untouched(lambda: compress("reacher", curated, tmp_path / "a", seed=3, **kwargs))
    torch.manual_seed(99)  # another global state gives the same numbers
    again = compress("reacher", curated, tmp_path / "b", seed=3, progress=False, **kwargs)
    assert torch.equal(first[1]["latent"], again[1]["latent"])
    run = dict(generations=2, popsize=4, warm_start_codes=4, seed=1, progress=False)
    result = untouched(lambda: optimize("reacher", "speed", first[0], first[1]["latent"], **run))
    torch.manual_seed(7)
    repeated = optimize("reacher", "speed", first[0], first[1]["latent"], **run)
    assert [h["fitness_mean"] for h in result["history"]] == [
        h["fitness_mean"] for h in repeated["history"]
    ]


def test_driver_logs_one_wandb_run_per_stage(tmp_path) -> None:
    pytest.importorskip("wandb")
    work, home = tmp_path / "work", tmp_path / "home"
    env = {
        **_temp_env(tmp_path),
        "WANDB_MODE": "offline",
        "WANDB_SILENT": "true",
        "HOME": str(home),  # wandb's own files (debug logs, settings) stay in this test's dir
        "WANDB_CACHE_DIR": str(tmp_path / "wandb_cache"),
        "WANDB_CONFIG_DIR": str(tmp_path / "wandb_config"),
        "WANDB_DATA_DIR": str(tmp_path / "wandb_data"),
    }
    out = _run_driver(
        *TINY,
        "logger.backend=wandb",
        f"paths.work_dir={work}",
        f"paths.results_dir={tmp_path / 'results'}",
        env=env,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    assert "while a run is active" not in out.stderr
    runs = sorted((work / "logs" / "wandb").glob("offline-run-*"))
    assert len(runs) == 2  # the compression stage's and PGPE's, each finished
    assert not (home / ".cache" / "wandb").exists() and not (home / ".config" / "wandb").exists()
    assert not _left_in_temp(tmp_path)


def test_ctrl_c_says_how_to_resume_in_one_line(tmp_path) -> None:
    """SIGINT mid-run: exit status 130, one line saying to rerun, no traceback."""
    import signal
    import time

    script = str(ROOT / "sota-implementations/pipeline/pipeline.py")
    work = tmp_path / "work"
    overrides = [*TINY, f"paths.work_dir={work}", "compression.iterations=100000"]
    process = subprocess.Popen(
        [sys.executable, script, *overrides],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    for line in process.stdout:  # interrupted in the (long) compression stage
        if line.startswith("[2/3 compression] occupancy_kl"):
            break
    time.sleep(3)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr[-4000:]
    assert "Traceback" not in stderr, stderr[-4000:]
    assert stderr.strip().splitlines()[-1] == (
        f"interrupted: rerun the same command to resume (every stage resumes from {work})"
    )
