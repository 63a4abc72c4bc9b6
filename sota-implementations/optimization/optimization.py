"""Q3 of the paper: does searching an occupancy-matched latent space solve tasks faster?

Per task and seed (Sec. 5.3, Fig. 3, App. F.3): PGPE in the OPC latent space
(O-PGPE), with the latent warm start (WS-O-PGPE), in the APC latent space
(A-PGPE), in the raw parameter space (P-PGPE), and TorchRL's SAC / TD3 / DDPG
with an actor of the compressed policy's shape. The latent spaces are the latent_dim = 2
autoencoders the Q2 script trained (``sota-implementations/compression``).

    python sota-implementations/compression/compression.py envs=[mountain_car]   # first
    python sota-implementations/optimization/optimization.py
    python sota-implementations/optimization/optimization.py methods=[O-PGPE,sac] seeds=[0]

Every run writes its learning curve atomically under ``paths.work_dir`` and is
skipped when rerun; the figure and the table cover every finished run
(``report_only=true`` reports them without starting the missing ones). They go
to ``results/`` beside this script only for the committed configuration (no
overrides but ``env``, ``report_only``, ``paths.*`` and ``torch_threads``)
with every configured run finished; any other run writes them to
``<work_dir>/results`` unless ``paths.results_dir`` is set. Each table says the
scale it was made at.
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from torch import nn
from torchrl.record.loggers import CSVLogger
from utils import plot_task, summary_rows, write_tables

from torchrl_opc._io import safe_torch_load, torch_save_atomic
from torchrl_opc._loggers import quiet_torchrl_info
from torchrl_opc._results import NEUTRAL_OVERRIDES, choose_results_dir
from torchrl_opc.baselines import make_baseline_trainer
from torchrl_opc.curation import CuratedDataset
from torchrl_opc.data import TrajectoryStore
from torchrl_opc.modules import PolicyAutoencoder, PolicySpec
from torchrl_opc.pipeline import compression_loss, optimize
from torchrl_opc.trainers import CompressionTrainer


def load_latent(cfg: DictConfig, which: str) -> tuple[PolicyAutoencoder, torch.Tensor]:
    """The Q2 autoencoder of ``cfg.latents[which]`` and the codes of its dataset."""
    latent = cfg.latents[which]
    curated = CuratedDataset.load(
        Path(cfg.paths.curation_dir) / cfg.env / f"curated_{latent.dataset}"
    )
    run_dir = (
        Path(cfg.paths.compression_dir)
        / cfg.env
        / f"{latent.dataset}_{latent.loss}_seed{latent.seed}"
    )
    autoencoder = PolicyAutoencoder.from_dataset(curated.params, latent_dim=cfg.latent_dim)
    loss = compression_loss(latent.loss, autoencoder, PolicySpec.for_env(cfg.env))
    checkpoint = CompressionTrainer.read_checkpoint(run_dir / "checkpoint.pt")
    if checkpoint["iteration"] != checkpoint["iterations"]:
        raise RuntimeError(
            f"the compression run {run_dir} stopped at iteration {checkpoint['iteration']} of "
            f"{checkpoint['iterations']}: finish it first (rerun compression.py)."
        )
    loss.load_state_dict(checkpoint["loss_module"])
    with torch.no_grad():
        return autoencoder, autoencoder.encode(curated.params)


def run_pgpe(cfg: DictConfig, method: str, task: str, seed: int) -> dict:
    """One PGPE run; returns its curve (population mean return per generation)."""
    warm = method.startswith("WS-")
    space = method.removeprefix("WS-").split("-")[0]  # "O", "A" or "P"
    if space == "P":
        curated = CuratedDataset.load(Path(cfg.paths.curation_dir) / cfg.env / "curated_OPC")
        decoder, encoded = nn.Identity(), curated.params  # search the parameters themselves
    else:
        decoder, encoded = load_latent(cfg, space)
    hyper = {
        "generations": cfg.pgpe.generations_per_env[cfg.env],
        "popsize": cfg.pgpe.popsize,
        "lr_decay": cfg.pgpe.lr_decay,
        **(cfg.warm_start.per_env[cfg.env] if warm else cfg.pgpe.per_env[cfg.env]),
        "warm_start_codes": cfg.warm_start.codes if warm else None,
    }
    result = optimize(cfg.env, task, decoder, encoded, seed=seed, progress=False, **hyper)
    history = result["history"]
    return {
        "env_steps": torch.tensor([h["env_steps"] for h in history], dtype=torch.float64),
        "returns": torch.tensor([h["fitness_mean"] for h in history]),
    }


def run_baseline(cfg: DictConfig, method: str, task: str, seed: int, run_dir: Path) -> dict:
    """One SAC / TD3 / DDPG run; returns its curve (deterministic evaluation returns).

    A run is not resumable mid-way: an interrupted one starts again from scratch,
    logging into a fresh ``attempt_<n>`` folder (the CSV logger appends to the
    files of an earlier attempt, and nothing here deletes them).
    """
    attempt = 1 + sum(1 for _ in run_dir.glob("attempt_*")) if run_dir.is_dir() else 1
    log_dir = run_dir / f"attempt_{attempt}"
    logger = CSVLogger(exp_name="logs", log_dir=str(log_dir))
    kwargs = {key: value for key, value in cfg.baselines.items() if not key.endswith("per_env")}
    kwargs["exploration_std"] = cfg.baselines.exploration_std_per_env[cfg.env]  # TD3 / DDPG
    trainer = make_baseline_trainer(
        method, cfg.env, task, logger=logger, seed=seed, progress_bar=False, **kwargs
    )
    torch.manual_seed(seed)  # TorchRL's exploration and sampling draw from the global RNG
    trainer.train()
    curve = trainer.evaluation.curve  # the seeded evaluation episodes' mean return
    return {
        "env_steps": torch.tensor([float(p["env_steps"]) for p in curve], dtype=torch.float64),
        "returns": torch.tensor([p["return_mean"] for p in curve]),
    }


def scale(cfg: DictConfig) -> str:
    """What a table was made at: the seeds and budgets (the table's seeds column: what ran)."""
    env, baselines = cfg.env, cfg.baselines
    return (
        f"Made at: {env}, seeds {list(cfg.seeds)}, latent_dim "
        f"{cfg.latent_dim} (Q2 latents {dict(cfg.latents)}); PGPE: "
        f"{cfg.pgpe.generations_per_env[env]} generations of {cfg.pgpe.popsize}, warm start "
        f"{cfg.warm_start.codes} codes; baselines: {baselines.total_frames} env steps, "
        f"{baselines.optim_steps_per_batch} gradient steps per {baselines.frames_per_batch} "
        f"frames, batch {baselines.batch_size}."
    )


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    work_dir = Path(cfg.paths.work_dir) / cfg.env
    reference = TrajectoryStore.load(Path(cfg.paths.curation_dir) / cfg.env / "trajectories")
    curated = CuratedDataset.load(Path(cfg.paths.curation_dir) / cfg.env / "curated_OPC")
    rows, tables, missing = [], [], 0
    for task in cfg.tasks_per_env[cfg.env]:
        curves = {method: [] for method in cfg.methods}
        for seed in cfg.seeds:  # seed-major: a stopped run has every method at some seeds
            for method in cfg.methods:
                run_file = work_dir / task / f"{method}_seed{seed}.pt"
                if not run_file.is_file():
                    if cfg.report_only:
                        missing += 1
                        continue
                    start = time.perf_counter()
                    if method.endswith("PGPE"):
                        curve = run_pgpe(cfg, method, task, seed)
                    else:
                        curve = run_baseline(cfg, method, task, seed, run_file.with_suffix(""))
                    run_file.parent.mkdir(parents=True, exist_ok=True)
                    torch_save_atomic(run_file, curve)
                    print(
                        f"[{cfg.env} {task}] {method} seed {seed}: final return "
                        f"{curve['returns'][-1]:.1f} after {int(curve['env_steps'][-1])} env "
                        f"steps ({time.perf_counter() - start:.0f} s)"
                    )
                curves[method].append(safe_torch_load(run_file, "Q3 learning curve"))
        curves = {method: runs for method, runs in curves.items() if runs}
        if curves:
            best = reference.episode_returns(task).mean(-1)[curated.policy_ids].max().item()
            tables.append((task, curves, best))
            rows += summary_rows(cfg.env, task, curves, best)
    if not rows:
        raise ValueError(f"no finished run under {str(work_dir)!r} to report (report_only=true).")
    results_dir = choose_results_dir(
        HydraConfig.get().overrides.task,
        explicit=cfg.paths.results_dir,
        committed=Path(__file__).parent / "results",
        elsewhere=Path(cfg.paths.work_dir) / "results",
        neutral=(*NEUTRAL_OVERRIDES, "env=", "report_only="),
        complete=not missing,  # a report of some of the configured runs is not committed
    )
    results_dir.mkdir(parents=True, exist_ok=True)
    for task, curves, dataset_best in tables:
        plot_task(cfg.env, task, curves, dataset_best, results_dir)
    write_tables(rows, results_dir, cfg.env, scale(cfg))
    print((results_dir / f"q3_{cfg.env}.md").read_text())
    if missing:
        print(f"{missing} configured runs are not finished (the seeds column says which ran)")
    print(f"table and figures in {results_dir}")


if __name__ == "__main__":
    quiet_torchrl_info()  # TorchRL INFO lines off the output (RL_LOGGING_LEVEL overrides)
    main()
