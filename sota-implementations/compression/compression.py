"""Q2 of the paper: does occupancy matching give a more behaviourally meaningful latent space?

Per env (Sec. 5.2, Fig. 2, App. F.2): for each curated dataset of the Q1 script
(top 5 % by the APC novelty and by the OPC uniqueness), collect 20 trajectories
per policy, train a ``PolicyAutoencoder`` with latent size 2 by Alg. 1 with the
APC loss (``ActionKLLoss``) and with the OPC loss (``OccupancyKLLoss``), decode a
uniform grid over the latent box the encoded dataset covers, and evaluate every
decoded policy on every task of the env.

    python sota-implementations/curation/curation.py          # first: the curated datasets
    python sota-implementations/compression/compression.py    # paper scale
    python sota-implementations/compression/compression.py envs=[reacher] scores=[OPC]

Every stage is resumable: trajectory stores resume by chunk, training from its
checkpoint, and finished grids are cached under ``paths.work_dir``; a run over
a subset of combinations (e.g. one score per process) adds to the same cache,
and the figures and table cover every combination of the config.
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig
from torchrl.record.loggers import get_logger
from utils import latent_grid, plot_env, summary_rows, write_tables

from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import CuratedDataset
from torchrl_opc.data import TrajectoryStore
from torchrl_opc.envs import TASKS
from torchrl_opc.modules import PolicyAutoencoder, PolicyPopulation, PolicySpec
from torchrl_opc.pipeline import compression_loss
from torchrl_opc.trainers import CompressionTrainer, policy_dataset


def train_autoencoder(
    cfg: DictConfig, env_name: str, loss_name: str, data, spec: PolicySpec, run_dir: Path
) -> PolicyAutoencoder:
    """Alg. 1 on one curated dataset; resumes from ``run_dir/checkpoint.pt``."""
    torch.manual_seed(cfg.seed)
    autoencoder = PolicyAutoencoder.from_dataset(data["params"], latent_dim=cfg.train.latent_dim)
    wandb_kwargs = {"offline": True, "project": "torchrl_opc"}
    logger = get_logger(
        cfg.logger.backend,
        logger_name=str(run_dir / "logs"),
        experiment_name=run_dir.name,
        wandb_kwargs=wandb_kwargs,
    )
    trainer = CompressionTrainer(
        compression_loss(loss_name, autoencoder, spec, k=cfg.train.k),
        data,
        lr=cfg.train.lr,
        batch_size=cfg.train.batch_size,
        inner_steps=cfg.train.inner_steps,
        iterations=cfg.train.iterations_per_env.get(env_name),
        coverage=cfg.train.coverage,
        logger=logger,
        log_interval=cfg.train.log_interval,
        checkpoint_path=run_dir / "checkpoint.pt",
        checkpoint_interval=cfg.train.checkpoint_interval,
        seed=cfg.seed,
    )
    start = time.perf_counter()
    history = trainer.train()
    loss_key = next(key for key in history.keys() if key.startswith("loss_"))
    print(
        f"[{run_dir.name}] {trainer.iterations} iterations x {trainer.inner_steps} steps "
        f"({time.perf_counter() - start:.0f} s this run), {loss_key} "
        f"{history[loss_key][:20].mean():.4g} (first 20) -> {history[loss_key][-20:].mean():.4g} "
        "(last 20)"
    )
    return autoencoder


def evaluate_grid(
    cfg: DictConfig, env_name: str, autoencoder: PolicyAutoencoder, params, run_dir: Path
) -> dict:
    """Decode the latent grid, roll every decoded policy out, return per-task grids."""
    spec = PolicySpec.for_env(env_name)
    with torch.no_grad():
        encoded = autoencoder.encode(params)
        codes, box = latent_grid(encoded, cfg.grid.size)
        decoded = autoencoder.decode(codes)
    store = PolicyPopulationCollector(
        env_name,
        PolicyPopulation(spec, decoded),
        trajectories_per_policy=cfg.grid.trajectories_per_cell,
        storage_dir=run_dir / "grid_trajectories",
        seed=cfg.seed,
        progress=False,
    ).collect()
    size = cfg.grid.size
    returns = {
        task: store.episode_returns(task).mean(-1).reshape(size, size) for task in TASKS[env_name]
    }
    return {"encoded": encoded, "box": box, "returns": returns}


def run_env(cfg: DictConfig, env_name: str, work_dir: Path) -> dict:
    """All configured combinations of one env; returns the grids and dataset returns."""
    spec = PolicySpec.for_env(env_name)
    curation_dir = Path(cfg.paths.curation_dir) / env_name
    reference = TrajectoryStore.load(curation_dir / "trajectories")  # Q1's one trajectory each
    results = {}
    for score in cfg.scores:
        curated = CuratedDataset.load(curation_dir / f"curated_{score}")
        dataset_returns = {
            task: reference.episode_returns(task)[curated.policy_ids].mean(-1)
            for task in TASKS[env_name]
        }
        data = None
        for loss_name in cfg.losses:
            run_dir = work_dir / f"{score}_{loss_name}"
            grid_file = run_dir / "grid.pt"
            if not grid_file.is_file():
                if data is None:
                    start = time.perf_counter()
                    store = PolicyPopulationCollector(
                        env_name,
                        curated.population(spec),
                        trajectories_per_policy=cfg.collector.trajectories_per_policy,
                        downsample=cfg.collector.downsample_per_env.get(env_name, 1),
                        storage_dir=work_dir / f"trajectories_{score}",
                        seed=cfg.seed,
                    ).collect()
                    data = policy_dataset(curated.params, store)
                    print(
                        f"[{env_name}] {score}: {len(store)} trajectories "
                        f"({time.perf_counter() - start:.0f} s)"
                    )
                autoencoder = train_autoencoder(cfg, env_name, loss_name, data, spec, run_dir)
                grid = evaluate_grid(cfg, env_name, autoencoder, curated.params, run_dir)
                tmp = grid_file.with_suffix(".tmp")
                torch.save(grid, tmp)
                tmp.replace(grid_file)
            grid = torch.load(grid_file, weights_only=False)
            results[(score, loss_name)] = {**grid, "dataset_returns": dataset_returns}
    return results


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    results_dir = Path(cfg.paths.results_dir or Path(__file__).parent / "results")
    results_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for env_name in cfg.envs:
        results = run_env(cfg, env_name, Path(cfg.paths.work_dir) / env_name)
        plot_env(env_name, results, results_dir)
        rows += summary_rows(env_name, results)
    write_tables(rows, results_dir)
    print((results_dir / "q2_table.md").read_text())


if __name__ == "__main__":
    main()
