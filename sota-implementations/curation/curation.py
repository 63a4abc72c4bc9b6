"""Q1 of the paper: does occupancy-based curation keep more rare, high-return policies?

Per env (Sec. 5.1, Fig. 1, App. F.1): draw N random policies (seed 0), collect one
reward-free trajectory each, score every policy by the APC novelty (eq. 2) and the
OPC uniqueness (eq. 5), keep the top 5 % by each, and compare the reward
distributions of the three sets on every task of the env.

    python sota-implementations/curation/curation.py                      # paper scale
    python sota-implementations/curation/curation.py envs=[reacher] population.num_policies=2000 \
        paths.work_dir=runs/curation_reacher_2000

Every stage is resumable: the trajectory store resumes by chunk, scores and
curated datasets are cached under ``paths.work_dir``. Tables and figures go to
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
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import (
    CuratedDataset,
    action_novelty,
    occupancy_uniqueness,
    sample_states,
    select_top,
)
from torchrl_opc.envs import TASKS
from torchrl_opc.modules import PolicyPopulation, PolicySpec


def score_env(cfg: DictConfig, env_name: str, work_dir: Path) -> dict:
    """Collect, score and curate one env; returns what the figures and table need."""
    num_policies = cfg.population.num_policies_per_env.get(env_name, cfg.population.num_policies)
    population = PolicyPopulation.uniform(
        PolicySpec.for_env(env_name),
        num_policies,
        generator=torch.Generator().manual_seed(cfg.seed),
    )
    start = time.perf_counter()
    store = PolicyPopulationCollector(
        env_name,
        population,
        trajectories_per_policy=cfg.collector.trajectories_per_policy,
        policies_per_chunk=cfg.collector.policies_per_chunk,
        storage_dir=work_dir / "trajectories",
        seed=cfg.seed,
    ).collect()
    print(f"[{env_name}] {len(store)} trajectories ({time.perf_counter() - start:.0f} s)")

    scores = {}
    for name in ("APC", "OPC"):
        path = work_dir / f"curated_{name}"
        if (path / "meta.json").is_file():
            scores[name] = CuratedDataset.load(path).all_scores
            continue
        start = time.perf_counter()
        if name == "OPC":
            score = occupancy_uniqueness(
                store,  # fitted chunk by chunk
                num_components=cfg.opc.num_components,
                covariance_type=cfg.opc.covariance_type,
                backend=cfg.opc.backend,
                reference=cfg.opc.reference,
                num_particles=cfg.opc.num_particles,
                stride=cfg.opc.stride_per_env.get(env_name, 1),
                seed=cfg.seed,
            )["score"]
        else:
            padded = store.trajectories(["observation"])
            states = sample_states(padded, cfg.apc.num_states, seed=cfg.seed)
            score = action_novelty(population, states, k=cfg.apc.k)
        ids = select_top(score, cfg.curation.fraction)
        CuratedDataset.from_scores(population, score, ids, name=name).save(path)
        scores[name] = score
        print(f"[{env_name}] {name} scores ({time.perf_counter() - start:.0f} s)")
    curated = {name: select_top(score, cfg.curation.fraction) for name, score in scores.items()}
    returns = {
        task: store.episode_returns(task).mean(-1) for task in TASKS[env_name]
    }  # mean over the policy's trajectories
    return {"returns": returns, "scores": scores, "curated": curated}


def scale(cfg: DictConfig) -> str:
    """What a table was made at: the envs, population sizes and scoring settings."""
    sizes = {
        env: cfg.population.num_policies_per_env.get(env, cfg.population.num_policies)
        for env in cfg.envs
    }
    opc, apc = cfg.opc, cfg.apc
    return (
        f"Made at: policies per env {sizes}, seed {cfg.seed}, "
        f"{cfg.collector.trajectories_per_policy} trajectory per policy, top "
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
