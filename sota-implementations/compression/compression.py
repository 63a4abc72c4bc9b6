"""Q2 of the paper: does occupancy matching give a more behaviorally meaningful latent space?

Per env (Sec. 5.2, Fig. 2, App. F.2): for each curated dataset of the Q1 script
(top 5 % by the APC novelty and by the OPC uniqueness), collect 20 trajectories
per policy, and for each seed (888, 999) train a ``PolicyAutoencoder`` with
latent_dim = 2 by Alg. 1 with the APC loss (``ActionKLLoss``) and with the OPC
loss (``OccupancyKLLoss``). Each latent space is judged by

* the rollout yardstick (:func:`torchrl_opc.evaluation.compression_yardstick`):
  a seeded subset of the dataset and its reconstructions rolled out from the
  same initial states, their occupancy KLs and return errors, beside three
  references (the untrained autoencoder, zero mean actions, the dataset's mean
  policy for everyone);
* latent maps: a uniform grid over the min-max box and over the 1-99 %
  quantile box of the encoded dataset, every decoded policy rolled out on every
  task of the env.

    python sota-implementations/curation/curation.py          # first: the curated datasets
    python sota-implementations/compression/compression.py    # paper scale
    python sota-implementations/compression/compression.py scores=[OPC] torch_threads=1

Every stage is resumable: trajectory stores resume by chunk, training from its
checkpoint, and finished evaluations are cached under ``paths.work_dir``; a run
over a subset (e.g. one score per process) adds to the same cache. Tables and
figures go to ``results/`` beside this script only for the committed
configuration (no overrides but ``paths.*`` and ``torch_threads``); any other
run writes them to ``<work_dir>/results`` unless ``paths.results_dir`` is set.
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from utils import plot_env, summary_rows, write_tables, yardstick_rows, zero_means

from torchrl_opc._io import read_json, safe_torch_load, torch_save_atomic, write_json_atomic
from torchrl_opc._loggers import check_logger_backend, quiet_torchrl_info, script_logger
from torchrl_opc._results import choose_results_dir
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import CuratedDataset
from torchrl_opc.data import TrajectoryStore, policy_dataset
from torchrl_opc.envs import TASKS
from torchrl_opc.evaluation import (
    CompressionYardstick,
    compression_yardstick,
    latent_grid,
    rollout_policies,
    seeded_subset,
    task_returns,
)
from torchrl_opc.modules import PolicyAutoencoder, PolicySpec
from torchrl_opc.pipeline import compression_loss
from torchrl_opc.trainers import CompressionTrainer


def _yardstick(cfg: DictConfig, env_name: str, original, reconstructed) -> dict:
    out = compression_yardstick(
        env_name,
        original,
        reconstructed,
        trajectories_per_policy=cfg.yardstick.trajectories_per_policy,
        seed=cfg.yardstick.seed,
    )
    return out.to_dict()


def run_config(cfg: DictConfig, env_name: str, loss_name: str) -> dict:
    """What determines a run's results: its data, training and evaluation settings."""
    train = OmegaConf.to_container(cfg.train)
    if loss_name != "occupancy_kl":  # the occupancy loss's own settings
        for key in (
            "k",
            "action_std",
            "bandwidth",
            "self_normalized",
            "length_normalized",
            "likelihood_stride_per_env",
        ):
            train.pop(key, None)
    else:
        strides = train.get("likelihood_stride_per_env", {})
        train["likelihood_stride_per_env"] = strides.get(env_name, 1)
    train["particle_stride_per_env"] = train.get("particle_stride_per_env", {}).get(env_name, 1)
    train["iterations_per_env"] = train["iterations_per_env"].get(env_name)
    for key in ("log_interval", "checkpoint_interval", "yardstick_interval"):
        train.pop(key, None)  # logging only
    return {
        "seed": cfg.seed,
        "collector": OmegaConf.to_container(cfg.collector),
        "train": train,
        "yardstick": OmegaConf.to_container(cfg.yardstick),
        "grid": OmegaConf.to_container(cfg.grid),
    }


def check_run_config(run_dir: Path, config: dict) -> None:
    """Record ``config`` in a new run dir; refuse a run dir made with another one."""
    path = run_dir / "config.json"
    if not path.is_file():
        if run_dir.is_dir() and any(run_dir.iterdir()):
            raise ValueError(
                f"{str(run_dir)!r} holds a run without a recorded configuration (made by an "
                "older version): delete that run dir, or use another paths.work_dir."
            )
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, config)
        return
    found = read_json(path, "Q2 run configuration")
    if found != config:
        flat_found, flat_new = _flat(found), _flat(config)
        diff = {
            key: (flat_found.get(key), flat_new.get(key))
            for key in sorted(set(flat_found) | set(flat_new))
            if flat_found.get(key) != flat_new.get(key)
        }
        raise ValueError(
            f"{str(run_dir)!r} holds a run made with other settings; (found, requested) per "
            f"differing field: {diff}. Use another paths.work_dir, or delete that run dir."
        )


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def yardstick_kwargs(cfg: DictConfig, env_name: str, params) -> dict:
    """The trainer's yardstick every ``train.yardstick_interval`` iterations (50 policies)."""
    interval = cfg.train.get("yardstick_interval")
    if not interval:
        return {}
    yardstick = CompressionYardstick.on_subset(
        env_name,
        params,
        50,
        subset_seed=cfg.seed,
        trajectories_per_policy=2,
        seed=cfg.yardstick.seed,
    )
    return {"yardstick": yardstick, "yardstick_interval": interval}


def train_autoencoder(
    cfg: DictConfig, env_name: str, loss_name: str, data, seed: int, run_dir: Path
) -> PolicyAutoencoder:
    """Alg. 1 on one curated dataset; resumes from ``run_dir/checkpoint.pt``."""
    spec = PolicySpec.for_env(env_name)
    torch.manual_seed(seed)
    autoencoder = PolicyAutoencoder.from_dataset(data["params"], latent_dim=cfg.train.latent_dim)
    logger = script_logger(cfg.logger.backend, run_dir / "logs", run_dir.name)  # wandb: its extra
    loss = compression_loss(
        loss_name,
        autoencoder,
        spec,
        k=cfg.train.k,
        action_std=cfg.train.action_std,
        bandwidth=cfg.train.bandwidth,
        particle_stride=cfg.train.particle_stride_per_env.get(env_name, 1),
        likelihood_stride=cfg.train.likelihood_stride_per_env.get(env_name, 1),
        self_normalized=cfg.train.self_normalized,
        length_normalized=cfg.train.length_normalized,
    )
    trainer = CompressionTrainer(
        loss,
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
        seed=seed,
        **yardstick_kwargs(cfg, env_name, data["params"]),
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


def evaluate_grids(cfg: DictConfig, env_name: str, autoencoder, params) -> dict:
    """Decode the latent grids of both boxes, roll every decoded policy out, per-task returns."""
    with torch.no_grad():
        encoded = autoencoder.encode(params)
    out = {"encoded": encoded, "boxes": {}, "returns": {}}
    size = cfg.grid.size
    for box_name, quantiles in (("minmax", (0.0, 1.0)), ("quantile", tuple(cfg.grid.quantiles))):
        codes, box = latent_grid(encoded, size, quantiles)
        with torch.no_grad():
            decoded = autoencoder.decode(codes)
        rollouts = rollout_policies(
            env_name, decoded, trajectories_per_policy=cfg.grid.trajectories_per_cell, seed=cfg.seed
        )
        out["boxes"][box_name] = box
        returns = task_returns(env_name, rollouts)
        out["returns"][box_name] = {
            task: returns[task].reshape(size, size) for task in TASKS[env_name]
        }
    return out


def run_env(cfg: DictConfig, env_name: str, work_dir: Path) -> tuple[dict, dict]:
    """All configured combinations of one env: latent-space results and the references."""
    spec = PolicySpec.for_env(env_name)
    curation_dir = Path(cfg.paths.curation_dir) / env_name
    reference = TrajectoryStore.load(curation_dir / "trajectories")  # Q1's one trajectory each
    results, references = {}, {}
    for score in cfg.scores:
        curated = CuratedDataset.load(curation_dir / f"curated_{score}")
        dataset_returns = {
            task: reference.episode_returns(task)[curated.policy_ids].mean(-1)
            for task in TASKS[env_name]
        }
        evaluation = seeded_subset(curated.params, cfg.yardstick.policies, cfg.yardstick.seed)
        ref_file = work_dir / f"{score}_references.pt"
        if not ref_file.is_file():
            ref_file.parent.mkdir(parents=True, exist_ok=True)
            torch.manual_seed(cfg.seeds[0])
            untrained = PolicyAutoencoder.from_dataset(curated.params, cfg.train.latent_dim)
            with torch.no_grad():
                candidates = {
                    "untrained autoencoder": untrained(evaluation),
                    "zero mean actions": zero_means(evaluation, spec),
                    "dataset mean policy": curated.params.mean(0).expand_as(evaluation).clone(),
                }
            refs = {k: _yardstick(cfg, env_name, evaluation, v) for k, v in candidates.items()}
            torch_save_atomic(ref_file, refs)
        references[score] = safe_torch_load(ref_file, "Q2 references")
        data = None
        for seed in cfg.seeds:
            for loss_name in cfg.losses:
                run_dir = work_dir / f"{score}_{loss_name}_seed{seed}"
                check_run_config(run_dir, run_config(cfg, env_name, loss_name))
                result_file = run_dir / "result.pt"
                if not result_file.is_file():
                    if data is None:
                        start = time.perf_counter()
                        store = PolicyPopulationCollector(
                            env_name,
                            curated.population(spec),
                            trajectories_per_policy=cfg.collector.trajectories_per_policy,
                            storage_dir=work_dir / f"trajectories_{score}",
                            seed=cfg.seed,
                        ).collect()
                        data = policy_dataset(curated.params, store)
                        print(
                            f"[{env_name}] {score}: {len(store)} trajectories "
                            f"({time.perf_counter() - start:.0f} s)"
                        )
                    autoencoder = train_autoencoder(cfg, env_name, loss_name, data, seed, run_dir)
                    start = time.perf_counter()
                    with torch.no_grad():
                        reconstructed = autoencoder(evaluation)
                    result = {
                        **evaluate_grids(cfg, env_name, autoencoder, curated.params),
                        "yardstick": _yardstick(cfg, env_name, evaluation, reconstructed),
                    }
                    torch_save_atomic(result_file, result)
                    print(f"[{run_dir.name}] evaluated ({time.perf_counter() - start:.0f} s)")
                result = safe_torch_load(result_file, "Q2 result")
                results[(score, loss_name, seed)] = {**result, "dataset_returns": dataset_returns}
    return results, references


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    check_logger_backend(cfg.logger.backend)  # e.g. wandb not installed: before any work
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    results_dir = choose_results_dir(
        HydraConfig.get().overrides.task,
        explicit=cfg.paths.results_dir,
        committed=Path(__file__).parent / "results",
        elsewhere=Path(cfg.paths.work_dir) / "results",
    )
    results_dir.mkdir(parents=True, exist_ok=True)
    rows, ruler = [], []
    for env_name in cfg.envs:
        results, references = run_env(cfg, env_name, Path(cfg.paths.work_dir) / env_name)
        for seed in cfg.seeds:
            for box in ("minmax", "quantile"):
                plot_env(env_name, results, seed, box, results_dir)
        rows += summary_rows(env_name, results)
        ruler += yardstick_rows(env_name, results, references)
    train = cfg.train
    scale = (
        f"Made at: envs {list(cfg.envs)}, seeds {list(cfg.seeds)}, the Q1 datasets of "
        f"{cfg.paths.curation_dir}, {cfg.collector.trajectories_per_policy} trajectories per "
        f"policy, latent_dim {train.latent_dim}, P = {train.batch_size}, I = {train.inner_steps}, "
        f"lr {train.lr}, coverage {train.coverage} (iterations per env: "
        f"{dict(train.iterations_per_env) or 'the coverage rule'}), occupancy loss k = {train.k}, "
        f"{train.action_std} std (bandwidth {train.bandwidth}), self_normalized "
        f"{train.self_normalized}, length_normalized {train.length_normalized}, likelihood "
        f"stride per env {dict(train.likelihood_stride_per_env) or 1}; "
        f"yardstick on {cfg.yardstick.policies} policies x "
        f"{cfg.yardstick.trajectories_per_policy} episodes; grids {cfg.grid.size} x "
        f"{cfg.grid.size} x {cfg.grid.trajectories_per_cell} episodes."
    )
    write_tables(rows, ruler, results_dir, scale)
    print((results_dir / "q2_yardstick.md").read_text())
    print(f"tables and figures in {results_dir}")


if __name__ == "__main__":
    quiet_torchrl_info()  # TorchRL INFO lines off the output (RL_LOGGING_LEVEL overrides)
    main()
