"""Q2 of the paper: does occupancy matching give a more behaviorally meaningful latent space?

Per env (Sec. 5.2, Fig. 2, App. F.2): for each curated dataset of the Q1 script
(top 5 % by the APC novelty and by the OPC uniqueness), collect 20 trajectories
per policy, and for each seed (888, 999) and latent dim (2; on hopper also 3,
App. F's ablation) train a ``PolicyAutoencoder`` by Alg. 1 with the APC loss
(``ActionKLLoss``) and with the OPC loss (``OccupancyKLLoss``). Each latent
space is judged by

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

Each finished run writes a small record (its settings, yardstick, grid returns
and encoded dataset; JSON) under ``results/records/<env>/``, which can be
committed as it finishes; a run whose record exists is skipped, and the tables
and figures are rebuilt from the records alone. Training resumes from its
checkpoint and trajectory stores by chunk under ``paths.work_dir``. A run of
part of the configuration (``envs=``, ``scores=``: e.g. one score per process)
writes the same records, and its tables and figures to ``<work_dir>/results``;
the committed tables are written only by the whole configuration (no overrides
but ``paths.*``, ``torch_threads``, ``stop_at`` and those two). With
``stop_at="YYYY-MM-DD HH:MM"`` (UTC, a session's end) a process starts no run
that would end after it (its expected time: the longest finished run of its
env, loss and dim) and moves on to the runs that fit. Any other configuration
writes records, tables and figures to ``<work_dir>/results`` unless
``paths.results_dir`` is set.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from utils import plot_env, summary_rows, write_tables, yardstick_rows, zero_means

from torchrl_opc._io import read_json, tensor_digest, write_json_atomic
from torchrl_opc._loggers import check_logger_backend, quiet_torchrl_info, script_logger
from torchrl_opc._results import (
    NEUTRAL_OVERRIDES,
    RunRecords,
    choose_results_dir,
    json_tree,
    made_with,
    run_locked,
    stop_reason,
    stop_time,
)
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

SUBSET_OVERRIDES = ("envs=", "scores=")
"""Overrides that run part of the committed configuration: its records are the committed ones
(each run's record depends on that run's settings only); its tables and figures are not."""

REFERENCES = ("untrained autoencoder", "zero mean actions", "dataset mean policy")
"""The reconstructions every latent space's yardstick is read against (one set per dataset)."""


def _yardstick(cfg: DictConfig, env_name: str, original, reconstructed) -> dict:
    out = compression_yardstick(
        env_name,
        original,
        reconstructed,
        trajectories_per_policy=cfg.yardstick.trajectories_per_policy,
        seed=cfg.yardstick.seed,
    )
    return out.to_dict()


def run_config(
    cfg: DictConfig, env_name: str, loss_name: str, latent_dim: int, dataset_digest: str
) -> dict:
    """What determines a run's results: its data (the curated parameters' digest), training
    and evaluation settings."""
    train = {**OmegaConf.to_container(cfg.train), "latent_dim": latent_dim}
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
    grid = OmegaConf.to_container(cfg.grid)
    grid.pop("size_3d")  # the run's own grid size only
    return {
        "seed": cfg.seed,
        "curated_params_sha256": dataset_digest,
        "collector": OmegaConf.to_container(cfg.collector),
        "train": train,
        "yardstick": OmegaConf.to_container(cfg.yardstick),
        "grid": {**grid, "size": grid_size(cfg, latent_dim)},
    }


def check_run_config(run_dir: Path, config: dict) -> None:
    """Record ``config`` in a new run dir; refuse a run dir made with another one."""
    path = run_dir / "config.json"
    if not path.is_file():
        if run_dir.is_dir() and any(f.name != ".lock" for f in run_dir.iterdir()):
            raise ValueError(
                f"{str(run_dir)!r} holds a run without a recorded configuration (made by an "
                "older version): delete that run dir, or use another paths.work_dir."
            )
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, config)
        return
    check_same_config(read_json(path, "Q2 run configuration"), config, str(run_dir))


def check_same_config(found: dict, config: dict, where: str) -> None:
    """Refuse a run (its dir or record, ``where``) made with other settings than ``config``."""
    if found != config:
        flat_found, flat_new = _flat(found), _flat(config)
        diff = {
            key: (flat_found.get(key), flat_new.get(key))
            for key in sorted(set(flat_found) | set(flat_new))
            if flat_found.get(key) != flat_new.get(key)
        }
        raise ValueError(
            f"{where!r} holds a run made with other settings; (found, requested) per "
            f"differing field: {diff}. Use another paths.work_dir, or delete that run."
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
    cfg: DictConfig, env_name: str, loss_name: str, latent_dim: int, data, seed: int, run_dir: Path
) -> PolicyAutoencoder:
    """Alg. 1 on one curated dataset; resumes from ``run_dir/checkpoint.pt``."""
    spec = PolicySpec.for_env(env_name)
    torch.manual_seed(seed)
    autoencoder = PolicyAutoencoder.from_dataset(data["params"], latent_dim=latent_dim)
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


def grid_size(cfg: DictConfig, latent_dim: int) -> int:
    """Cells per latent coordinate: ``grid.size`` for 2 dims, ``grid.size_3d`` for 3."""
    sizes = {2: cfg.grid.size, 3: cfg.grid.size_3d}
    if latent_dim not in sizes:
        raise ValueError(f"latent maps are drawn for latent_dim 2 or 3, got {latent_dim}.")
    return int(sizes[latent_dim])


def evaluate_grids(cfg: DictConfig, env_name: str, autoencoder, params) -> dict:
    """Decode the latent grids of both boxes, roll every decoded policy out, per-task returns
    (``[size] * latent_dim`` each, as nested lists) and the encoded dataset."""
    with torch.no_grad():
        encoded = autoencoder.encode(params)
    size = grid_size(cfg, encoded.shape[1])
    out = {"encoded": encoded.round(decimals=4), "size": size, "boxes": {}, "returns": {}}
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
            task: returns[task].reshape([size] * encoded.shape[1]).round(decimals=3)
            for task in TASKS[env_name]
        }
    return out


def as_tensors(record: dict) -> dict:
    """A run record's grids, boxes and codes as tensors again (for the tables and figures)."""
    return {
        **record,
        "encoded": torch.tensor(record["encoded"]),
        "boxes": {box: torch.tensor(value) for box, value in record["boxes"].items()},
        "returns": {
            box: {task: torch.tensor(grid) for task, grid in grids.items()}
            for box, grids in record["returns"].items()
        },
    }


def run_name(score: str, loss_name: str, latent_dim: int, seed: int) -> str:
    return f"{score}_{loss_name}_d{latent_dim}_seed{seed}"


def trajectories(cfg: DictConfig, env_name: str, score: str, curated, work_dir: Path):
    """The stored trajectories of a curated dataset (resumable), as a policy dataset."""
    start = time.perf_counter()
    store = PolicyPopulationCollector(
        env_name,
        curated.population(PolicySpec.for_env(env_name)),
        trajectories_per_policy=cfg.collector.trajectories_per_policy,
        storage_dir=work_dir / f"trajectories_{score}",
        seed=cfg.seed,
    ).collect()
    print(f"[{env_name}] {score}: {len(store)} trajectories ({time.perf_counter() - start:.0f} s)")
    return policy_dataset(curated.params, store)


def returns_of(curation_dir: Path, curated, env_name: str) -> dict:
    """The curated policies' median and best return per task (Q1's one episode each)."""
    reference = TrajectoryStore.load(curation_dir / "trajectories", verify=True)
    out = {}
    for task in TASKS[env_name]:
        returns = reference.episode_returns(task)[curated.policy_ids].mean(-1)
        out[task] = {"median": returns.median().item(), "best": returns.max().item()}
    return out


def training_data(
    cfg: DictConfig, env_name: str, score: str, curated, work_dir: Path, curation_dir: Path
) -> tuple:
    """A curated dataset's stored trajectories (see :func:`trajectories`) and the curated
    policies' returns (see :func:`returns_of`)."""
    data = trajectories(cfg, env_name, score, curated, work_dir)
    return data, returns_of(curation_dir, curated, env_name)


def train_run(
    cfg: DictConfig,
    env_name: str,
    records: RunRecords,
    key: tuple,
    config: dict,
    load_data: Callable[[], tuple],
    evaluation,
    run_dir: Path,
) -> None:
    """One Q2 run (``key``: score, loss, latent dim, seed) trained and judged in ``run_dir``
    on the data of ``load_data`` (see :func:`training_data`); its record written."""
    score, loss_name, dim, seed = key
    check_run_config(run_dir, config)
    data, dataset_returns = load_data()
    result = train_and_judge(cfg, env_name, loss_name, dim, seed, data, evaluation, run_dir)
    result.update(dataset=score, config=config, dataset_returns=dataset_returns)
    records.write("runs", run_name(*key), json_tree(result))


def train_and_judge(
    cfg, env_name: str, loss_name: str, dim: int, seed: int, data, evaluation, run_dir: Path
) -> dict:
    """One latent space: trained (resumable), its latent maps and its yardstick on the
    ``evaluation`` policies."""
    start = time.perf_counter()
    autoencoder = train_autoencoder(cfg, env_name, loss_name, dim, data, seed, run_dir)
    train_seconds = time.perf_counter() - start
    start = time.perf_counter()
    params = data["params"]
    with torch.no_grad():
        reconstructed = autoencoder(evaluation)
    result = {
        "env": env_name,
        "loss": loss_name,
        "latent_dim": dim,
        "seed": seed,
        "train_seconds": train_seconds,
        **evaluate_grids(cfg, env_name, autoencoder, params),
        "yardstick": _yardstick(cfg, env_name, evaluation, reconstructed),
    }
    result["evaluate_seconds"] = time.perf_counter() - start
    print(f"[{run_dir.name}] evaluated ({result['evaluate_seconds']:.0f} s)")
    return result


def expected_seconds(records: RunRecords, loss_name: str, dim: int) -> float:
    """How long a run takes: the longest finished one of its env, loss and dim, trained and
    judged (0 with none finished; a dataset's first run also collects its trajectories)."""
    return max(
        (
            record["train_seconds"] + record["evaluate_seconds"]
            for record in records.read_all("runs")
            if record["loss"] == loss_name and record["latent_dim"] == dim
        ),
        default=0.0,
    )


def run_env(
    cfg: DictConfig, env_name: str, work_dir: Path, records: RunRecords, deadline: float | None
) -> tuple:
    """All configured runs of one env (each skipped if its record exists, none started that
    would not end before ``deadline``, see :func:`stop_reason`): latent-space results and the
    references, read back from the records, and the runs left to another process or time."""
    spec = PolicySpec.for_env(env_name)
    curation_dir = Path(cfg.paths.curation_dir) / env_name
    dims = [int(dim) for dim in cfg.latent_dims_per_env[env_name]]
    results, references, skipped = {}, {}, []
    for score in cfg.scores:
        curated = CuratedDataset.load(curation_dir / f"curated_{score}")
        digest = tensor_digest(curated.params.to(torch.float32))
        evaluation = seeded_subset(curated.params, cfg.yardstick.policies, cfg.yardstick.seed)
        load_data = functools.cache(  # the score's trajectories, collected for its first run
            functools.partial(training_data, cfg, env_name, score, curated, work_dir, curation_dir)
        )
        for dim in dims:
            ref_name = f"{score}_d{dim}"
            ref_config = {
                "seed": cfg.seed,
                "curated_params_sha256": digest,
                "latent_dim": dim,
                "untrained_seed": int(cfg.seeds[0]),  # the untrained autoencoder's weights
                "yardstick": OmegaConf.to_container(cfg.yardstick),
            }
            if not records.has("references", ref_name):
                torch.manual_seed(cfg.seeds[0])
                untrained = PolicyAutoencoder.from_dataset(curated.params, dim)
                with torch.no_grad():
                    candidates = {
                        "untrained autoencoder": untrained(evaluation),
                        "zero mean actions": zero_means(evaluation, spec),
                        "dataset mean policy": curated.params.mean(0).expand_as(evaluation).clone(),
                    }
                refs = {k: _yardstick(cfg, env_name, evaluation, v) for k, v in candidates.items()}
                records.write("references", ref_name, {"config": ref_config, **json_tree(refs)})
            found = records.read("references", ref_name)
            where = str(records.path("references", ref_name))
            check_same_config(found["config"], ref_config, where)
            references[(score, dim)] = {k: v for k, v in found.items() if k in REFERENCES}
            for seed in cfg.seeds:
                for loss_name in cfg.losses:
                    name = run_name(score, loss_name, dim, seed)
                    config = run_config(cfg, env_name, loss_name, dim, digest)
                    if not records.has("runs", name):
                        reason = stop_reason(
                            deadline, functools.partial(expected_seconds, records, loss_name, dim)
                        )
                        if reason is not None:
                            print(f"[{name}] not started (stop_at {cfg.stop_at} UTC: {reason})")
                            skipped.append(name)
                            continue
                        run_dir = work_dir / name
                        left = run_locked(
                            run_dir,
                            "training a Q2 run",
                            lambda name=name: not records.has("runs", name),
                            functools.partial(
                                train_run,
                                cfg,
                                env_name,
                                records,
                                (score, loss_name, dim, seed),
                                config,
                                load_data,
                                evaluation,
                                run_dir,
                            ),
                        )
                        if left is not None:  # another process trains it or collects data
                            print(f"[{name}] skipped: {left}")
                            skipped.append(name)
                            continue
                    record = records.read("runs", name)
                    check_same_config(record["config"], config, str(records.path("runs", name)))
                    results[(score, loss_name, dim, seed)] = as_tensors(record)
    return results, references, skipped


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    check_logger_backend(cfg.logger.backend)  # e.g. wandb not installed: before any work
    made_with()  # the code this process runs, read before any record is written
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    deadline = stop_time(cfg.stop_at)  # a bad value is refused before any work
    if deadline is not None and deadline <= time.time():
        print(f"nothing started: stop_at {cfg.stop_at} UTC has passed")
        return
    overrides = HydraConfig.get().overrides.task
    where = dict(
        explicit=cfg.paths.results_dir,
        committed=Path(__file__).parent / "results",
        elsewhere=Path(cfg.paths.work_dir) / "results",
        neutral=(*NEUTRAL_OVERRIDES, *SUBSET_OVERRIDES, "stop_at="),
        refresh=cfg.refresh_results,
    )
    records_dir = choose_results_dir(overrides, **where) / "records"  # a subset's are the same
    runs = {}  # env -> (results, references, runs skipped)
    for env_name in cfg.envs:
        records = RunRecords(records_dir, env_name, "Q2")
        work_dir = Path(cfg.paths.work_dir) / env_name
        runs[env_name] = run_env(cfg, env_name, work_dir, records, deadline)
    subset = any(override.lstrip("+~").startswith(SUBSET_OVERRIDES) for override in overrides)
    # a run held by another process or not started: not the whole configuration, whose
    # tables and figures are written together, from every record, or not at all
    complete = not subset and not any(skipped for *_, skipped in runs.values())
    results_dir = choose_results_dir(overrides, **where, complete=complete)
    results_dir.mkdir(parents=True, exist_ok=True)
    rows, ruler = [], []
    for env_name, (results, references, _) in runs.items():
        for dim in cfg.latent_dims_per_env[env_name]:
            for seed in cfg.seeds:
                for box in ("minmax", "quantile"):
                    plot_env(env_name, results, int(dim), seed, box, results_dir)
        rows += summary_rows(env_name, results)
        ruler += yardstick_rows(env_name, results, references)
    train = cfg.train
    scale = (
        f"Made at: envs {list(cfg.envs)}, latent dims per env "
        f"{ {env: list(cfg.latent_dims_per_env[env]) for env in cfg.envs} }, seeds "
        f"{list(cfg.seeds)}, the Q1 datasets of "
        f"{cfg.paths.curation_dir}, {cfg.collector.trajectories_per_policy} trajectories per "
        f"policy, P = {train.batch_size}, I = {train.inner_steps}, "
        f"lr {train.lr}, coverage {train.coverage} (iterations per env: "
        f"{dict(train.iterations_per_env) or 'the coverage rule'}), occupancy loss k = {train.k}, "
        f"{train.action_std} std (bandwidth {train.bandwidth}), self_normalized "
        f"{train.self_normalized}, length_normalized {train.length_normalized}, likelihood "
        f"stride per env {dict(train.likelihood_stride_per_env) or 1}; "
        f"yardstick on {cfg.yardstick.policies} policies x "
        f"{cfg.yardstick.trajectories_per_policy} episodes; grids {cfg.grid.size} per "
        f"coordinate at 2 dims, {cfg.grid.size_3d} at 3, x {cfg.grid.trajectories_per_cell} "
        "episodes."
    )
    write_tables(rows, ruler, results_dir, scale)
    print((results_dir / "q2_yardstick.md").read_text())
    print(f"tables and figures in {results_dir}")


if __name__ == "__main__":
    quiet_torchrl_info()  # TorchRL INFO lines off the output (RL_LOGGING_LEVEL overrides)
    main()
