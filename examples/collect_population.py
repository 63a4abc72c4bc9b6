"""
Collect a random policy population and summarize it on every task of its env.
=============================================================================

The first stage of the paper's pipeline (Sec. 4, App. E): draw policies with
weights ~ U(-2.5, 2.5), roll each one out with deterministic actions in a
reward-free batched env, store the trajectories on disk, then score the
stored trajectories on each downstream task.

    python examples/collect_population.py --env mountain_car --num-policies 5000
    python examples/collect_population.py --storage-dir runs/mc_5000   # keep (and resume) it

Without ``--storage-dir`` the store lives in a temporary directory, removed at
the end.
"""

import argparse
import contextlib
import tempfile
import time

import torch

from torchrl_opc._loggers import quiet_torchrl_info
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.envs import ENV_NAMES, TASKS
from torchrl_opc.modules import PolicyPopulation, PolicySpec


def main() -> None:
    parser = argparse.ArgumentParser(
        description="Collect a random policy population and summarize it on every task of its env."
    )
    parser.add_argument(
        "--env",
        default="mountain_car",
        help=f"one of {ENV_NAMES}, or any registered Gymnasium id (e.g. HalfCheetah-v5)",
    )
    parser.add_argument("--num-policies", type=int, default=5000)
    parser.add_argument("--trajectories-per-policy", type=int, default=1)
    parser.add_argument("--storage-dir", default=None, help="store directory (resumable)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    spec = PolicySpec.for_env(args.env)
    population = PolicyPopulation.uniform(
        spec, args.num_policies, generator=torch.Generator().manual_seed(args.seed)
    )
    print(f"{args.num_policies} random {args.env} policies, {spec.num_params} parameters each")
    if args.storage_dir is None:
        where = tempfile.TemporaryDirectory(prefix="opc_trajectories_")  # removed at the end
    else:
        where = contextlib.nullcontext(args.storage_dir)
    with where as storage_dir:
        collector = PolicyPopulationCollector(
            args.env,
            population,
            trajectories_per_policy=args.trajectories_per_policy,
            storage_dir=storage_dir,
            seed=args.seed,
        )
        todo, chunks = len(collector), collector.num_chunks  # chunks not yet in the store
        start = time.perf_counter()
        store = collector.collect()
        seconds = time.perf_counter() - start
        steps = store.num_steps
        if todo == chunks:  # all of it collected now: a rate
            done = f"{steps:,} env steps in {seconds:.1f} s ({steps / seconds:,.0f}/s)"
        elif todo:  # resumed: the earlier chunks were not collected now
            done = f"resumed: {todo} of {chunks} chunks collected now ({seconds:.1f} s)"
        else:
            done = "nothing left to collect: read from the store"
        kept = storage_dir if args.storage_dir else "a temporary directory (removed at the end)"
        print(f"stored {len(store)} trajectories in {kept}; {done}")
        summarize(store, args.env)


def summarize(store, env_name: str) -> None:
    """Episode lengths and per-task returns of the stored trajectories."""
    lengths = store.trajectory_lengths().float()
    print(
        f"episode length: mean {lengths.mean():.1f}, "
        f"min {lengths.min():.0f}, max {lengths.max():.0f}"
    )
    print(f"{'task':<12} {'mean':>10} {'p95':>10} {'max':>10} {'nonzero':>8}")
    for task in TASKS[env_name]:
        returns = store.episode_returns(task).flatten()
        print(
            f"{task:<12} {returns.mean():10.2f} {returns.quantile(0.95):10.2f} "
            f"{returns.max():10.2f} {(returns != 0).float().mean():8.1%}"
        )


if __name__ == "__main__":
    quiet_torchrl_info()  # TorchRL INFO lines off the output (RL_LOGGING_LEVEL overrides)
    main()
