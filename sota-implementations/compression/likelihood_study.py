"""Which likelihood should OccupancyKLLoss score trajectories with? Judged by rollouts.

For each env: curate the top 5 % of ``--num-policies`` random policies by the
OPC score, collect ``--trajectories`` deterministic episodes of each, train an
autoencoder (latent_dim = 2, Alg. 1) with every candidate loss for
``--iterations`` mini-batches, and judge each by the rollout yardstick
(:func:`torchrl_opc.evaluation.compression_yardstick`) on a seeded subset of the
dataset: the mixture-occupancy KL in both directions, the mean per-policy KL
and the mean absolute return error over the env's tasks. Three references
bracket the numbers: the untrained autoencoder, a reconstruction whose mean
actions are all zero, and the dataset's mean policy given to everyone.

    python sota-implementations/compression/likelihood_study.py
    python sota-implementations/compression/likelihood_study.py --envs reacher --iterations 50

Everything is cached under ``--work-dir`` (rerunning skips finished variants);
each env's ``results.json`` holds the settings it was made with, and a rerun (or
``--report-only``, ``--merge``) with other settings is refused, naming them. The
table is printed, and written to ``--results`` only when that is given.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from utils import zero_means

from torchrl_opc._fingerprints import describe_differences, differences
from torchrl_opc._io import read_json, write_json_atomic
from torchrl_opc._loggers import quiet_torchrl_info
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.data import policy_dataset
from torchrl_opc.envs import TASKS
from torchrl_opc.evaluation import compression_yardstick, seeded_subset
from torchrl_opc.modules import PolicyAutoencoder, PolicySpec
from torchrl_opc.objectives import ActionKLLoss, OccupancyKLLoss
from torchrl_opc.pipeline import curate
from torchrl_opc.trainers import CompressionTrainer

PARTICLE_STRIDE = {"mountain_car": 10, "reacher": 1, "hopper": 2}
CURATION_STRIDE = {"mountain_car": 10, "reacher": 1, "hopper": 2}
VARIANTS = {
    "action_kl": {},
    "policy": {"action_std": "policy"},
    "original": {"action_std": "original"},
    "fixed_0.05": {"action_std": "fixed", "bandwidth": 0.05},
    "fixed_0.1": {"action_std": "fixed", "bandwidth": 0.1},
    "fixed_0.3": {"action_std": "fixed", "bandwidth": 0.3},
    "fixed_1.0": {"action_std": "fixed", "bandwidth": 1.0},
    "fixed_0.1_ratio": {"action_std": "fixed", "bandwidth": 0.1, "self_normalized": False},
    "fixed_0.3_ratio": {"action_std": "fixed", "bandwidth": 0.3, "self_normalized": False},
    "original_ratio": {"action_std": "original", "self_normalized": False},
}


def train(env_name, variant, data, spec, args, run_dir: Path) -> PolicyAutoencoder:
    torch.manual_seed(args.seed)
    autoencoder = PolicyAutoencoder.from_dataset(data["params"], latent_dim=2)
    if variant == "action_kl":
        loss = ActionKLLoss(autoencoder, spec)
    else:
        loss = OccupancyKLLoss(
            autoencoder,
            spec,
            k=args.k,
            particle_stride=PARTICLE_STRIDE[env_name],
            **VARIANTS[variant],
        )
    CompressionTrainer(
        loss,
        data,
        lr=args.lr,
        batch_size=5,
        inner_steps=args.inner_steps,
        iterations=args.iterations,
        checkpoint_path=run_dir / "checkpoint.pt",
        seed=args.seed,
        progress=False,
    ).train()
    return autoencoder


def summarize(env_name: str, out) -> dict:
    return {
        "kl_forward": out["kl_forward"].item(),
        "kl_reverse": out["kl_reverse"].item(),
        "kl_per_policy": out["kl_per_policy"].item(),
        "return_error": {task: out["return_error", task].item() for task in TASKS[env_name]},
    }


def _work(args, env_name: str, work_dir: str | None = None) -> Path:
    """The work dir of one env (and score) of a study."""
    suffix = "" if args.score == "OPC" else f"_{args.score}"
    return Path(work_dir or args.work_dir) / f"{env_name}{suffix}"


CACHE_FORMAT = "torchrl_opc.likelihood_study"


def cache_settings(args, env_name: str) -> dict:
    """Every setting that shapes an env's cached results (what its cache is keyed by)."""
    return {
        "format": CACHE_FORMAT,
        "env": env_name,
        **{
            name: getattr(args, name)
            for name in (
                "num_policies",
                "trajectories",
                "iterations",
                "inner_steps",
                "k",
                "lr",
                "eval_policies",
                "seed",
                "score",
            )
        },
    }


def read_cache(cache: Path, args, env_name: str) -> dict:
    """The cached results of ``cache`` (``{}`` if none), refused if made with other settings."""
    if not cache.is_file():
        return {}
    found = read_json(cache, "likelihood study results")
    wanted = cache_settings(args, env_name)
    settings = found.get("settings") if isinstance(found, dict) else None
    if settings != wanted or not isinstance(found.get("results"), dict):
        diff = describe_differences(
            differences(settings if isinstance(settings, dict) else {}, wanted)
        )
        raise ValueError(
            f"{str(cache)!r} holds results made with other settings ({diff or 'no settings'}): "
            "move it away, or choose another --work-dir for these settings."
        )
    return found["results"]


def write_cache(cache: Path, args, env_name: str, results: dict) -> None:
    """Write ``results`` with the settings they were made with, atomically."""
    write_json_atomic(cache, {"settings": cache_settings(args, env_name), "results": results})


def run_env(env_name: str, args) -> dict:
    work = (
        Path(args.work_dir) / env_name
        if args.score == "OPC"
        else Path(args.work_dir) / f"{env_name}_APC"
    )
    spec = PolicySpec.for_env(env_name)
    curated = curate(
        env_name,
        work / "curation",
        score=args.score,
        num_policies=args.num_policies,
        stride=CURATION_STRIDE[env_name],
        seed=args.seed,
        progress=False,
    )
    store = PolicyPopulationCollector(
        env_name,
        curated.population(spec),
        trajectories_per_policy=args.trajectories,
        storage_dir=work / "trajectories",
        seed=args.seed,
        progress=False,
    ).collect()
    data = policy_dataset(curated.params, store)
    evaluation = seeded_subset(curated.params, args.eval_policies, seed=1)

    def yardstick(reconstructed: torch.Tensor) -> dict:
        out = compression_yardstick(
            env_name, evaluation, reconstructed, trajectories_per_policy=3, seed=args.seed + 1
        )
        return summarize(env_name, out)

    cache = work / "results.json"
    results = read_cache(cache, args, env_name)
    torch.manual_seed(args.seed)
    untrained = PolicyAutoencoder.from_dataset(curated.params, latent_dim=2)
    references = {
        "untrained": lambda: untrained(evaluation).detach(),
        "zero_means": lambda: zero_means(evaluation, spec),
        "dataset_mean": lambda: curated.params.mean(0).expand_as(evaluation).clone(),
    }
    for name, make in references.items():
        if name not in results:
            results[name] = yardstick(make())
    for variant in args.variants:
        if variant in results:
            continue
        start = time.perf_counter()
        autoencoder = train(env_name, variant, data, spec, args, work / variant)
        seconds = time.perf_counter() - start
        with torch.no_grad():
            results[variant] = {**yardstick(autoencoder(evaluation)), "train_seconds": seconds}
        print(f"[{env_name}] {variant}: {results[variant]}", flush=True)
        write_cache(cache, args, env_name, results)
    write_cache(cache, args, env_name, results)
    return results


def table(all_results: dict, args) -> str:
    lines = [
        f"Scale: top 5 % of {args.num_policies} random policies ({args.score} score), "
        f"{args.trajectories} trajectories each, {args.iterations} mini-batches of 5 x "
        f"{args.inner_steps} inner steps, k = {args.k}, Adam {args.lr}, latent_dim 2, seed "
        f"{args.seed}; yardstick on {args.eval_policies} dataset policies x 3 trajectories.",
        "",
        "| env | reconstruction | KL fwd | KL rev | KL per policy | mean return error "
        "(mean over tasks) | train s |",
        "|---|---|---|---|---|---|---|",
    ]
    for env_name, results in all_results.items():
        for name, row in results.items():
            error = sum(row["return_error"].values()) / len(row["return_error"])
            seconds = f"{row['train_seconds']:.0f}" if "train_seconds" in row else ""
            lines.append(
                f"| {env_name} | {name} | {row['kl_forward']:.3g} | {row['kl_reverse']:.3g} | "
                f"{row['kl_per_policy']:.3g} | {error:.3g} | {seconds} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["reacher", "mountain_car", "hopper"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--num-policies", type=int, default=5000)
    parser.add_argument("--trajectories", type=int, default=10)
    parser.add_argument("--iterations", type=int, default=400)
    parser.add_argument("--inner-steps", type=int, default=5)
    parser.add_argument("--k", type=int, default=30)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--eval-policies", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--score", default="OPC", choices=["OPC", "APC"])
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--work-dir", default="runs/likelihood_study")
    parser.add_argument("--results", default=None, help="write the table here (a .md file)")
    parser.add_argument("--report-only", action="store_true", help="tabulate the cached results")
    parser.add_argument(
        "--merge", nargs="*", default=[], help="work dirs of other runs of the same scale to add"
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.report_only:  # the cached results only: nothing is curated, collected or trained
        all_results = {}
        for env_name in args.envs:
            all_results[env_name] = read_cache(
                _work(args, env_name) / "results.json", args, env_name
            )
    else:
        all_results = {env_name: run_env(env_name, args) for env_name in args.envs}
    for other in args.merge:  # variants run by other processes (one cache per process)
        for env_name, results in all_results.items():
            cache = _work(args, env_name, other) / "results.json"
            for name, row in read_cache(cache, args, env_name).items():
                results.setdefault(name, row)
    text = table(all_results, args)
    print(text)
    if args.results:
        Path(args.results).write_text(text)


if __name__ == "__main__":
    quiet_torchrl_info()  # TorchRL INFO lines off the output (RL_LOGGING_LEVEL overrides)
    main()
