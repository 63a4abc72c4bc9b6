"""Tests of the pipeline's stage functions that the sota tests do not reach."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_opc.curation import CuratedDataset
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


def test_curate_completes_a_save_cut_before_its_commit(tmp_path) -> None:
    """A kill or a full disk between curated_APC/meta.json and tensors.pt left a folder that
    the next curate refused as its own damage; it holds no dataset, and curate saves it."""
    args = dict(num_policies=40, fraction=0.1, score="APC", progress=False)
    curated = curate("reacher", tmp_path, **args)
    folder = tmp_path / "curated_APC"
    (folder / "tensors.pt").unlink()  # what a save stopped at its commit leaves
    assert not CuratedDataset.is_saved(folder)
    with pytest.raises(ValueError, match="no tensors.pt, so a save there was interrupted"):
        CuratedDataset.load(folder)
    again = curate("reacher", tmp_path, **args)
    assert CuratedDataset.is_saved(folder)
    assert again.policy_ids.tolist() == curated.policy_ids.tolist()
    assert CuratedDataset.load(folder).policy_ids.tolist() == curated.policy_ids.tolist()


def test_stages_refuse_each_others_work_dir(tmp_path) -> None:
    """compress(..., overwrite=True) in curate's work dir deleted curate's store (both keep
    trajectories/ there) and curate was refused later: each stage refuses the other's dir."""
    from torchrl_opc.pipeline import compress

    args = dict(num_policies=40, fraction=0.1, score="APC", progress=False)
    curated = curate("reacher", tmp_path / "curation", **args)
    store = tmp_path / "curation" / "trajectories" / "meta.json"
    before = store.read_bytes()
    with pytest.raises(ValueError, match=r"is curate's work dir \(it holds curated_APC\.finger"):
        compress(
            "reacher", curated, tmp_path / "curation", batch_size=2, overwrite=True, progress=False
        )
    assert store.read_bytes() == before
    assert not (tmp_path / "curation" / "compression.fingerprint.json").exists()
    again = curate("reacher", tmp_path / "curation", **args)
    assert again.policy_ids.tolist() == curated.policy_ids.tolist()
    tiny = dict(trajectories_per_policy=1, batch_size=2, inner_steps=1, k=5, iterations=1)
    compress("reacher", curated, tmp_path / "compression", progress=False, **tiny)
    fingerprint = tmp_path / "compression" / "compression.fingerprint.json"
    written = fingerprint.stat().st_mtime_ns
    compress("reacher", curated, tmp_path / "compression", progress=False, **tiny)
    assert fingerprint.stat().st_mtime_ns == written  # a rerun rewrote it every time
    with pytest.raises(ValueError, match="is compress's work dir .*compression.fingerprint"):
        curate("reacher", tmp_path / "compression", **args)


def test_stage_arguments_are_refused_before_any_folder(tmp_path) -> None:
    """A bogus or absent device and a k beyond any mini-batch's particles were refused only
    after the fingerprint was written and the trajectories collected; num_policies=10**9 left a
    .stage.lock: every one is refused first, and no folder is made."""
    from torchrl_opc.modules import PolicyPopulation
    from torchrl_opc.pipeline import compress

    pop = PolicyPopulation.uniform(
        PolicySpec.for_env("reacher"), 8, generator=torch.Generator().manual_seed(0)
    )
    curated = CuratedDataset.from_scores(pop, torch.zeros(8), [0, 1, 2, 3], "OPC")
    work = tmp_path / "work"
    bad = [({"device": "bogus"}, "device must be a torch device")]
    if not torch.cuda.is_available():
        bad.append(({"device": "cuda"}, "has no CUDA"))
    bad.append(({"k": 10**6, "batch_size": 2}, "k must not exceed the particles"))
    for kwargs, match in bad:
        with pytest.raises(ValueError, match=match):
            compress("reacher", curated, work, trajectories_per_policy=1, progress=False, **kwargs)
        assert not work.exists()
    with pytest.raises(ValueError, match="num_policies=1000000000 asks for"):
        curate("reacher", work, num_policies=10**9, progress=False)
    assert not work.exists()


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


@pytest.mark.parametrize("experiment", ["pipeline", "curation", "compression", "optimization"])
def test_a_plain_run_writes_no_tracked_file(experiment) -> None:
    """The quickstart rewrote the committed figures on every newcomer's machine: each script's
    committed configuration writes results/ only with refresh_results=true."""
    from omegaconf import OmegaConf

    from torchrl_opc._results import choose_results_dir

    script_dir = ROOT / "sota-implementations" / experiment
    cfg = OmegaConf.load(script_dir / "config.yaml")
    assert cfg.refresh_results is False and cfg.paths.results_dir is None
    where = dict(explicit=None, committed=script_dir / "results", elsewhere="work/results")
    assert choose_results_dir([], **where, refresh=cfg.refresh_results) == Path("work/results")
    assert choose_results_dir([], **where, refresh=True) == script_dir / "results"


def test_refreshing_the_committed_results_from_another_configuration_is_refused(tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    before = _digests(COMMITTED)
    out = _run_driver(*TINY, "refresh_results=true", cwd=cwd, env=_temp_env(tmp_path))
    assert out.returncode != 0
    assert "refresh_results=true writes the committed results/" in out.stderr
    assert "curation.num_policies=200" in out.stderr
    assert _digests(COMMITTED) == before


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
    kept = r"the best curated standard policy \(-?[0-9.]+\) is reconstructed at -?[0-9]+% "
    assert re.search(kept + r"of its return, the best of its top 10 at -?[0-9]+%", out.stdout)
    # it ends with a three-line summary of the whole run
    last = out.stdout.splitlines()[-3:]
    assert last[0].startswith("[summary] curation kept 10 of 200"), last
    assert last[1] == f"[summary] figures in {figure.parent.relative_to(cwd)}", last
    assert re.fullmatch(r"\[summary\] healthy: (yes|no: .+)", last[2]), last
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
    out = _run_driver("task=flying", f"paths.work_dir={tmp_path / 'work'}")
    assert out.returncode != 0
    assert "Unknown task 'flying'" in out.stderr
    assert "[1/3 curation]" not in out.stdout  # refused before the first stage
    assert not (tmp_path / "work").exists()  # nothing collected, not even hydra's folder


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
        "HOME": str(home),  # where wandb would write its debug logs and caches by default
        "MPLCONFIGDIR": str(tmp_path / "matplotlib"),  # matplotlib's font cache: not ours
    }
    for variable in ("WANDB_SILENT", "WANDB_CACHE_DIR", "WANDB_CONFIG_DIR", "WANDB_DATA_DIR"):
        env.pop(variable, None)  # the script's own settings are under test
    home.mkdir()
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
    assert list(home.iterdir()) == []  # wandb's debug logs and caches went under the logs
    assert "wandb:" not in out.stdout + out.stderr  # silent: no banner or summary lines
    assert not _left_in_temp(tmp_path)


def test_ctrl_c_says_how_to_resume_in_one_line(tmp_path) -> None:
    """SIGINT mid-run: exit status 130, one line saying to rerun, no traceback.

    A shell starts a background job (``pytest ... &``, ``nohup``) with SIGINT ignored, and an
    ignored signal stays ignored across ``exec``, so the script would never see the interrupt.
    A handled one is reset to the default: the script is started while this process handles
    SIGINT. It is killed if the test fails (with 100,000 iterations it would run for hours).
    """
    import signal

    script = str(ROOT / "sota-implementations/pipeline/pipeline.py")
    work = tmp_path / "work"
    overrides = [*TINY, f"paths.work_dir={work}", "compression.iterations=100000"]
    handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        process = subprocess.Popen(
            [sys.executable, script, *overrides],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
    finally:
        signal.signal(signal.SIGINT, handler)
    try:
        for line in process.stdout:  # interrupted in the (long) compression stage
            if line.startswith("[2/3 compression] occupancy_kl"):
                break
        time.sleep(3)
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=120)
    finally:
        process.kill()
        process.wait()
    assert process.returncode == 130, stderr[-4000:]
    assert "Traceback" not in stderr, stderr[-4000:]
    assert stderr.strip().splitlines()[-1] == (
        f"interrupted: rerun the same command to resume (every stage resumes from {work})"
    )


# ---------------------------------------------------------------- seeds, APC's k, resumed histories


def test_numpy_integer_seeds_run_the_stages_as_ints(tmp_path) -> None:
    """A seed ``check_seed`` accepts (a NumPy integer) is used as the int it checked."""
    import numpy as np

    from torchrl_opc.pipeline import compress, optimize

    args = dict(num_policies=20, fraction=0.25, score="APC", progress=False)
    curated = curate("reacher", tmp_path / "np_curation", seed=np.int64(2), **args)
    plain = curate("reacher", tmp_path / "curation", seed=2, **args)
    assert curated.policy_ids.tolist() == plain.policy_ids.tolist()
    assert (tmp_path / "np_curation" / "curated_APC.fingerprint.json").read_text() == (
        tmp_path / "curation" / "curated_APC.fingerprint.json"
    ).read_text()
    kwargs = dict(
        loss="action_kl", trajectories_per_policy=1, batch_size=2, inner_steps=1, iterations=2
    )
    autoencoder, codes = compress(
        "reacher", plain, tmp_path / "np_a", seed=np.int64(3), progress=False, **kwargs
    )
    _, plain_codes = compress("reacher", plain, tmp_path / "a", seed=3, progress=False, **kwargs)
    assert torch.equal(codes["latent"], plain_codes["latent"])
    run = dict(generations=2, popsize=4, warm_start_codes=4, progress=False)
    result = optimize("reacher", "speed", autoencoder, codes["latent"], seed=np.int64(1), **run)
    again = optimize("reacher", "speed", autoencoder, codes["latent"], seed=1, **run)
    assert [h["fitness_mean"] for h in result["history"]] == [
        h["fitness_mean"] for h in again["history"]
    ]


def test_curate_checks_the_apc_neighbors_before_collecting(tmp_path, monkeypatch) -> None:
    from torchrl_opc import pipeline
    from torchrl_opc.collectors import PolicyPopulationCollector

    def never(*args, **kwargs):
        pytest.fail("the collection ran before k was checked")

    monkeypatch.setattr(PolicyPopulationCollector, "collect", never)
    work = tmp_path / "work"
    for kwargs, match in (
        (dict(num_policies=2), r"k must be smaller than num_policies.*got k=15 and num_policies=2"),
        (dict(num_policies=20, k=20), "got k=20 and num_policies=20"),
        (dict(num_policies=20, k=0), "k must be a positive int"),
        (dict(num_policies=20, k=True), "k must be a positive int"),
    ):
        with pytest.raises(ValueError, match=match):
            pipeline.curate("reacher", work, score="APC", progress=False, **kwargs)
        with pytest.raises(ValueError, match=match):
            pipeline.check_pipeline("reacher", "speed", curation={"score": "APC", **kwargs})
    assert not work.exists()  # nothing was written
    pipeline.check_pipeline("reacher", "speed", curation={"num_policies": 2})  # OPC: no k


def test_curate_apc_takes_k(tmp_path) -> None:
    """k is the APC score's neighbors; the default's fingerprint is the one before k existed."""
    import json

    from torchrl_opc.curation import action_novelty, sample_states
    from torchrl_opc.data import TrajectoryStore
    from torchrl_opc.modules import PolicyPopulation

    args = dict(num_policies=12, fraction=0.25, score="APC", progress=False)
    curated = curate("reacher", tmp_path / "k3", k=3, **args)
    population = PolicyPopulation.uniform(
        PolicySpec.for_env("reacher"), 12, generator=torch.Generator().manual_seed(0)
    )
    store = TrajectoryStore.load(tmp_path / "k3" / "trajectories")
    states = sample_states(store.trajectories(["observation"]), 100, seed=0)
    assert torch.equal(curated.all_scores, action_novelty(population, states, k=3))
    fingerprint = json.loads((tmp_path / "k3" / "curated_APC.fingerprint.json").read_text())
    assert fingerprint["k"] == 3
    args["num_policies"] = 20
    default = curate("reacher", tmp_path / "default", **args)
    fingerprint = json.loads((tmp_path / "default" / "curated_APC.fingerprint.json").read_text())
    assert "k" not in fingerprint  # as written before k was an argument: caches stay valid
    explicit = curate("reacher", tmp_path / "default", k=15, **args)  # the same cache
    assert explicit.policy_ids.tolist() == default.policy_ids.tolist()
    with pytest.raises(ValueError, match="k: found None, requested 14"):
        curate("reacher", tmp_path / "default", k=14, **args)


def test_a_resumed_optimize_keeps_the_whole_history(tmp_path, monkeypatch) -> None:
    """Killed after a checkpoint and resumed: the result is the uninterrupted run's, all of it."""
    from torchrl_opc.pipeline import optimize
    from torchrl_opc.trainers import PGPETrainer

    spec = PolicySpec.for_env("reacher")
    decoder = torch.nn.Identity()  # P-PGPE: the codes are the policies' parameters
    encoded = torch.rand(6, spec.num_params, generator=torch.Generator().manual_seed(0)) - 0.5
    args = dict(generations=4, popsize=4, warm_start_codes=4, seed=5, progress=False)
    straight = optimize(
        "reacher", "radial", decoder, encoded, save_trainer_file=tmp_path / "a" / "run", **args
    )
    save = PGPETrainer._save_trainer

    def killed_after_generation_2(self) -> None:
        save(self)
        if self.pgpe.generation == 2:
            raise KeyboardInterrupt  # a kill right after the checkpoint of generation 2

    path = tmp_path / "b" / "run"
    monkeypatch.setattr(PGPETrainer, "_save_trainer", killed_after_generation_2)
    with pytest.raises(KeyboardInterrupt):
        optimize("reacher", "radial", decoder, encoded, save_trainer_file=path, **args)
    monkeypatch.setattr(PGPETrainer, "_save_trainer", save)
    resumed = optimize("reacher", "radial", decoder, encoded, save_trainer_file=path, **args)
    cached = optimize("reacher", "radial", decoder, encoded, save_trainer_file=path, **args)
    for result in (resumed, cached):
        assert len(result["history"]) == 4
        assert result["history"][0]["fitness_mean"] != 0  # a curve worth keeping
        for got, expected in zip(result["history"], straight["history"], strict=True):
            assert set(got) == set(expected)
            assert torch.equal(got.pop("center"), expected["center"])
            assert got == {k: v for k, v in expected.items() if k != "center"}


def test_a_resumed_optimize_checks_its_checkpointed_history(tmp_path, monkeypatch) -> None:
    """A checkpoint without the curve (an older torchrl_opc) resumes with a warning; a curve
    that is not one entry per generation is refused, naming the checkpoint."""
    from torchrl_opc._io import pack_checked, torch_save_atomic, unpack_checked
    from torchrl_opc.pipeline import HISTORY_MODULE, optimize
    from torchrl_opc.trainers import PGPETrainer
    from torchrl_opc.trainers.pgpe import CHECKPOINT_FORMAT, CHECKPOINT_VERSION

    spec = PolicySpec.for_env("reacher")
    encoded = torch.rand(6, spec.num_params, generator=torch.Generator().manual_seed(0)) - 0.5
    args = dict(generations=3, popsize=4, warm_start_codes=None, seed=5, progress=False)
    save = PGPETrainer._save_trainer

    def killed_after_generation_2(self) -> None:
        save(self)
        if self.pgpe.generation == 2:
            raise KeyboardInterrupt

    def interrupted(path):
        monkeypatch.setattr(PGPETrainer, "_save_trainer", killed_after_generation_2)
        with pytest.raises(KeyboardInterrupt):
            optimize(
                "reacher", "radial", torch.nn.Identity(), encoded, save_trainer_file=path, **args
            )
        monkeypatch.setattr(PGPETrainer, "_save_trainer", save)

    def edit_checkpoint(path, change):
        state = unpack_checked(
            path, torch.load(path), CHECKPOINT_FORMAT, CHECKPOINT_VERSION, "", ""
        )
        change(state)
        torch_save_atomic(path, pack_checked(CHECKPOINT_FORMAT, CHECKPOINT_VERSION, state))

    old = tmp_path / "old" / "run"
    interrupted(old)
    edit_checkpoint(old, lambda state: state.pop(HISTORY_MODULE))
    with pytest.warns(UserWarning, match="older torchrl_opc.*history starts"):
        result = optimize(
            "reacher", "radial", torch.nn.Identity(), encoded, save_trainer_file=old, **args
        )
    assert len(result["history"]) == 1  # the generations after the resume, as before
    damaged = tmp_path / "damaged" / "run"
    interrupted(damaged)
    edit_checkpoint(damaged, lambda state: state[HISTORY_MODULE]["entries"].pop())
    with pytest.raises(ValueError, match=r"run' holds 1 generations of history, but PGPE ran 2"):
        optimize(
            "reacher", "radial", torch.nn.Identity(), encoded, save_trainer_file=damaged, **args
        )
    edit_checkpoint(damaged, lambda state: state[HISTORY_MODULE]["entries"][0].pop("center"))
    with pytest.raises(ValueError, match=r"run'.*bad 'pgpe_history' state \(entry 0"):
        optimize(
            "reacher", "radial", torch.nn.Identity(), encoded, save_trainer_file=damaged, **args
        )
