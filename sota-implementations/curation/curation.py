"""Q1 of the paper: does occupancy-based curation keep more rare, high-return policies?

Per env (Sec. 5.1, Fig. 1, App. F.1): draw N random policies (seed 0), collect one
reward-free trajectory each, score every policy by the APC novelty (eq. 2) and the
OPC uniqueness (eq. 5), keep the top 5 % by each, and compare the reward
distributions of the three sets on every task of the env.

    python sota-implementations/curation/curation.py                      # paper scale
    python sota-implementations/curation/curation.py envs=[reacher] population.num_policies=2000 \
        paths.work_dir=runs/curation_reacher_2000

Every stage is resumable: the trajectory store resumes by chunk, and the curated
datasets are cached under ``paths.work_dir`` by the pipeline's
:func:`~torchrl_opc.pipeline.curate`, fingerprinted by every setting that shapes
them: a rerun with other settings there is refused, naming them, unless
``overwrite=true``. Tables and figures go to
``results/`` beside this script only for the committed configuration (no
overrides but ``paths.*`` and ``torch_threads``); any other run writes them to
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
from utils import plot_env, summary_rows, write_tables

from torchrl_opc._loggers import quiet_torchrl_info
from torchrl_opc._results import choose_results_dir
from torchrl_opc.data import TrajectoryStore
from torchrl_opc.envs import TASKS
from torchrl_opc.pipeline import curate


def score_env(cfg: DictConfig, env_name: str, work_dir: Path) -> dict:
    """Collect, score and curate one env with the pipeline's stage (:func:`curate`, one per
    score on one store); returns what the figures and table need.

    The stage fingerprints every setting that shapes a dataset, so a rerun with other
    settings in the same work dir is refused, naming them (``overwrite=true`` replaces them).
    """
    num_policies = cfg.population.num_policies_per_env.get(env_name, cfg.population.num_policies)
    common = dict(
        num_policies=num_policies,
        fraction=cfg.curation.fraction,
        seed=cfg.seed,
        overwrite=cfg.overwrite,
        progress=True,
    )
    options = {
        "OPC": dict(
            stride=cfg.opc.stride_per_env.get(env_name, 1),
            num_components=cfg.opc.num_components,
            covariance_type=cfg.opc.covariance_type,
            mixture_backend=cfg.opc.backend,
            reference=cfg.opc.reference,
            num_particles=cfg.opc.num_particles,
        ),
        "APC": dict(num_states=cfg.apc.num_states, k=cfg.apc.k),
    }
    curated = {}
    for name in ("APC", "OPC"):
        start, saved = time.perf_counter(), work_dir / f"curated_{name}" / "tensors.pt"
        before = saved.stat().st_mtime_ns if saved.is_file() else None
        curated[name] = curate(env_name, work_dir, score=name, **common, **options[name])
        seconds = time.perf_counter() - start
        loaded = before is not None and saved.stat().st_mtime_ns == before
        done = "dataset loaded" if loaded else f"scores ({seconds:.0f} s)"
        print(f"[{env_name}] {name} {done}")
    store = TrajectoryStore.load(work_dir / "trajectories", verify=True)
    returns = {
        task: store.episode_returns(task).mean(-1) for task in TASKS[env_name]
    }  # mean over the policy's trajectories
    scores = {name: dataset.all_scores for name, dataset in curated.items()}
    kept = {name: dataset.policy_ids for name, dataset in curated.items()}
    return {"returns": returns, "scores": scores, "curated": kept}


def scale(cfg: DictConfig) -> str:
    """What a table was made at: the envs, population sizes and scoring settings."""
    sizes = {
        env: cfg.population.num_policies_per_env.get(env, cfg.population.num_policies)
        for env in cfg.envs
    }
    opc, apc = cfg.opc, cfg.apc
    return (
        f"Made at: policies per env {sizes}, seed {cfg.seed}, 1 trajectory per policy, top "
        f"{cfg.curation.fraction:.0%} kept; OPC: {opc.num_components} {opc.covariance_type} "
        f"components, reference {opc.reference}, {opc.num_particles} particles, stride "
        f"{dict(opc.stride_per_env)}; APC: {apc.num_states} states, k_n = {apc.k}."
    )


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    results_dir = choose_results_dir(
        HydraConfig.get().overrides.task,
        explicit=cfg.paths.results_dir,
        committed=Path(__file__).parent / "results",
        refresh=cfg.refresh_results,
        elsewhere=Path(cfg.paths.work_dir) / "results",
    )
    results_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for env_name in cfg.envs:
        out = score_env(cfg, env_name, Path(cfg.paths.work_dir) / env_name)
        plot_env(env_name, out["returns"], out["scores"], out["curated"], results_dir)
        rows += summary_rows(env_name, out["returns"], out["curated"])
    write_tables(rows, results_dir, scale(cfg))
    print((results_dir / "q1_table.md").read_text())
    print(f"tables and figures in {results_dir}")


if __name__ == "__main__":
    quiet_torchrl_info()  # TorchRL INFO lines off the output (RL_LOGGING_LEVEL overrides)
    main()
