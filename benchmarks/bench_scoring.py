"""Curation scoring speed: 50,000 policies per env, torch EM against scikit-learn.

For each env, on synthetic random-walk states of the env's shapes:

* ``mountain_car``: d = 2, 1 trajectory of 200 steps (999 steps downsampled by 5);
* ``reacher``: d = 6, 4 trajectories of 50 steps;
* ``hopper``: d = 11, 5 trajectories of variable length (log-normal, median 26,
  mean ~35, clipped to [3, 200] steps, padded to 200).

it reports the wall time of :func:`~torchrl_opc.curation.occupancy_uniqueness`
split into the mixture fits (``fit_gmms``) and the Monte Carlo scoring
(``uniqueness_from_gmms``, the same for both backends), for the torch backend on
all policies and for the sklearn backend (``n_jobs`` processes of one thread),
extrapolated from a subset when the whole loop would take more than
``--sklearn-budget`` seconds (said so in the output). It also times the APC
score (:func:`~torchrl_opc.curation.action_novelty`) on ``--apc-states``
shared states.

    python benchmarks/bench_scoring.py                      # all envs, 50,000 policies
    python benchmarks/bench_scoring.py --envs hopper --num-policies 5000
"""

import argparse
import json
import math
import os
import time

import torch
from tensordict import TensorDict

from torchrl_opc.curation import (
    DEFAULT_REFERENCE_SIZE,
    action_novelty,
    fit_gmms,
    sample_states,
    uniqueness_from_gmms,
)
from torchrl_opc.data import MASK_KEY
from torchrl_opc.modules import PolicyPopulation, PolicySpec

SHAPES = {  # (trajectories per policy, padded steps, state dims)
    "mountain_car": (1, 200, 2),
    "reacher": (4, 50, 6),
    "hopper": (5, 200, 11),
}


def synthetic_trajectories(env_name: str, num_policies: int, seed: int = 0) -> TensorDict:
    """Random walks with a per-policy step scale (some near-degenerate), Hopper-like lengths."""
    n, steps, d = SHAPES[env_name]
    gen = torch.Generator().manual_seed(seed)
    obs = torch.empty(num_policies, n, steps, d)
    mask = torch.ones(num_policies, n, steps, dtype=torch.bool)
    for start in range(0, num_policies, 5000):  # in blocks: the cumsum temporaries stay small
        m = min(5000, num_policies - start)
        scale = torch.exp(torch.randn(m, 1, 1, 1, generator=gen) * 1.5 - 3)
        start_state = torch.randn(m, 1, 1, d, generator=gen)
        init_noise = 5e-3 * torch.randn(m, n, 1, d, generator=gen)
        walk = torch.randn(m, n, steps, d, generator=gen).mul_(scale).cumsum_(2)
        obs[start : start + m] = start_state + init_noise + walk
        if env_name == "hopper":
            lengths = torch.exp(3.26 + 0.77 * torch.randn(m, n, generator=gen))
            lengths = lengths.round().clamp(3, steps).long()
            mask[start : start + m] = torch.arange(steps) < lengths.unsqueeze(-1)
    obs[~mask] = 0
    return TensorDict({"observation": obs, MASK_KEY: mask}, batch_size=[num_policies, n, steps])


def timed(fn, *args, **kwargs):
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


def bench_env(env_name: str, args: argparse.Namespace) -> dict:
    td = synthetic_trajectories(env_name, args.num_policies)
    obs, mask = td["observation"], td[MASK_KEY]
    fit_kwargs = {"num_components": 3, "covariance_type": "full", "seed": 0}
    result = {
        "env": env_name,
        "num_policies": args.num_policies,
        "valid_states_per_policy": round(mask.flatten(1).sum(1).float().mean().item(), 1),
    }
    gmms, torch_fit_s = timed(fit_gmms, obs, mask, backend="torch", **fit_kwargs)
    _, mc_s = timed(uniqueness_from_gmms, gmms, reference=args.reference, seed=0)
    result.update(torch_fit_s=round(torch_fit_s, 1), monte_carlo_s=round(mc_s, 1))
    result["torch_total_s"] = round(torch_fit_s + mc_s, 1)

    # scikit-learn: time a probe, then all policies or an extrapolation from a subset
    probe = min(args.num_policies, 200 * args.n_jobs)
    _, probe_s = timed(
        fit_gmms, obs[:probe], mask[:probe], backend="sklearn", n_jobs=args.n_jobs, **fit_kwargs
    )
    if probe_s * args.num_policies / probe <= args.sklearn_budget:
        subset = args.num_policies
    else:
        subset = max(probe, min(args.num_policies, int(args.sklearn_budget / 4 * probe / probe_s)))
    # a random subset: the data are ordered by nothing, but do not trust that
    idx = torch.randperm(args.num_policies, generator=torch.Generator().manual_seed(1))[:subset]
    _, sk_s = timed(
        fit_gmms, obs[idx], mask[idx], backend="sklearn", n_jobs=args.n_jobs, **fit_kwargs
    )
    sklearn_fit_s = sk_s * args.num_policies / subset
    result.update(
        sklearn_fit_s=round(sklearn_fit_s, 1),
        sklearn_fit_measured_on=subset,
        sklearn_extrapolated=subset < args.num_policies,
        sklearn_total_s=round(sklearn_fit_s + mc_s, 1),
        fit_speedup=round(sklearn_fit_s / torch_fit_s, 1),
        total_speedup=round((sklearn_fit_s + mc_s) / (torch_fit_s + mc_s), 1),
    )

    spec = PolicySpec.for_env(env_name)
    population = PolicyPopulation.uniform(
        spec, args.num_policies, generator=torch.Generator().manual_seed(0)
    )
    low, high = torch.tensor(spec.obs_low), torch.tensor(spec.obs_high)
    states = sample_states(td, args.apc_states, seed=0)  # synthetic walks: map into bounds
    states = low + (high - low) * torch.sigmoid(states)
    _, apc_s = timed(action_novelty, population, states)
    result["apc_s"] = round(apc_s, 1)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(SHAPES), choices=list(SHAPES))
    parser.add_argument("--num-policies", type=int, default=50_000)
    parser.add_argument("--reference", type=int, default=DEFAULT_REFERENCE_SIZE)
    parser.add_argument("--apc-states", type=int, default=100)
    parser.add_argument("--n-jobs", type=int, default=2, help="sklearn worker processes")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    parser.add_argument(
        "--sklearn-budget",
        type=float,
        default=120.0,
        help="seconds above which the sklearn loop is extrapolated from a subset",
    )
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(
        f"torch threads: {torch.get_num_threads()}, cpus: {os.cpu_count()}, "
        f"reference: {args.reference}, "
        f"load average: {os.getloadavg()[0]:.1f}"
    )
    for env_name in args.envs:
        result = bench_env(env_name, args)
        print(json.dumps(result))
        if result["sklearn_extrapolated"]:
            print(
                f"  ({env_name}: the sklearn fit time is extrapolated from "
                f"{result['sklearn_fit_measured_on']} of {result['num_policies']} policies)"
            )
        target = "under" if result["torch_total_s"] < 300 else "OVER"
        print(
            f"  {env_name}: torch {result['torch_total_s']:.0f} s ({target} 5 min), sklearn "
            f"{result['sklearn_total_s']:.0f} s, fit x{result['fit_speedup']}, total "
            f"x{result['total_speedup']}, APC {result['apc_s']:.0f} s; "
            f"{math.ceil(result['valid_states_per_policy'])} states per policy"
        )


if __name__ == "__main__":
    main()
