"""Q1 of the paper: does occupancy-based curation keep more rare, high-return policies?

Per env (Sec. 5.1, Fig. 1, App. F.1): draw N random policies (seed 0), collect one
reward-free trajectory each, score every policy by the APC novelty (eq. 2) and the
OPC uniqueness (eq. 5), keep the top 5 % by each, and compare the reward
distributions of the three sets on every task of the env.

    python sota-implementations/curation/curation.py                      # paper scale
    python sota-implementations/curation/curation.py envs=[reacher] population.num_policies=2000

Every stage is resumable: the trajectory store resumes by chunk, scores and
curated datasets are cached under ``paths.work_dir``.
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig
from utils import plot_env, summary_rows, write_tables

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
    trajectories = store.trajectories()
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
                trajectories,
                num_components=cfg.opc.num_components,
                covariance_type=cfg.opc.covariance_type,
                backend=cfg.opc.backend,
                reference=cfg.opc.reference,
                num_particles=cfg.opc.num_particles,
                stride=cfg.opc.stride_per_env.get(env_name, 1),
                seed=cfg.seed,
            )["score"]
        else:
            states = sample_states(trajectories, cfg.apc.num_states, seed=cfg.seed)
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


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    results_dir = Path(cfg.paths.results_dir or Path(__file__).parent / "results")
    results_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for env_name in cfg.envs:
        out = score_env(cfg, env_name, Path(cfg.paths.work_dir) / env_name)
        plot_env(env_name, out["returns"], out["scores"], out["curated"], results_dir)
        rows += summary_rows(env_name, out["returns"], out["curated"])
    write_tables(rows, results_dir)
    print((results_dir / "q1_table.md").read_text())


if __name__ == "__main__":
    main()
