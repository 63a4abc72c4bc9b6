"""Many PGPE searches in one batched env against one search at a time.

``S`` hopper ``forward`` searches (popsize 8, latent_dim 3, one random
autoencoder's decoder each; budget ``--env-steps`` each) run by one
:class:`~torchrl_opc.collectors.SearchCollector`, against the same searches
run one after the other (each alone in its own collector of 8 slots: what a
user of one ``PGPE`` at a time gets), and against the population collector's
own valid-steps/s on random hoppers in the same run (the targets of the issue:
64 searches >= 0.6x the collector, >= 20x one search at a time). Valid env
steps per second over all searches; evaluation episodes off.

    python benchmarks/bench_searches.py                # 64 searches (~3 minutes)
    python benchmarks/bench_searches.py --searches 8 --env-steps 2000
"""

import argparse
import json
import time

import torch
from bench_collection import collector_steps_per_s

from torchrl_opc.collectors import Search, SearchCollector
from torchrl_opc.modules import PolicyAutoencoder, PolicySpec
from torchrl_opc.optim import PGPE


def make_searches(num_searches: int, env_steps: int) -> list[Search]:
    """``num_searches`` hopper ``forward`` searches, each with its own decoder and seed."""
    spec = PolicySpec.for_env("hopper")
    searches = []
    for seed in range(num_searches):
        torch.manual_seed(seed)  # the decoder's initialization
        decoder = PolicyAutoencoder(spec.num_params, 3).decode
        pgpe = PGPE(3, 8, center_lr=0.11, stdev_lr=0.1, seed=seed)
        searches.append(Search(pgpe, "forward", env_steps, decoder=decoder, seed=seed))
    return searches


def run(searches: list[Search]) -> float:
    """Valid env steps per second of one collector over ``searches``."""
    start = time.perf_counter()
    for batch in SearchCollector("hopper", searches):
        for k, index in enumerate(batch["search"].tolist()):
            searches[index].pgpe.tell(batch["fitness"][k])
    seconds = time.perf_counter() - start
    return sum(search.env_steps_used for search in searches) / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--searches", type=int, default=64)
    parser.add_argument("--env-steps", type=int, default=4000, help="budget of each search")
    parser.add_argument("--alone", type=int, default=8, help="searches timed one at a time")
    parser.add_argument("--collector-policies", type=int, default=50_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    together = run(make_searches(args.searches, args.env_steps))
    one_at_a_time = [run([search]) for search in make_searches(args.alone, args.env_steps)]
    alone = sum(one_at_a_time) / len(one_at_a_time)
    collector = collector_steps_per_s("hopper", args.collector_policies, seed=0)
    result = {
        "searches": args.searches,
        "together_steps_per_s": together,
        "alone_steps_per_s": alone,
        "collector_steps_per_s": collector,
        "x_alone": together / alone,
        "x_collector": together / collector,
    }
    print(json.dumps(result))
    print()
    print(
        "| searches | together steps/s | one at a time steps/s | x one at a time (>= 20) "
        "| collector steps/s | x collector (>= 0.6) |"
    )
    print("|---|---|---|---|---|---|")
    print(
        f"| {args.searches} | {together:,.0f} | {alone:,.0f} | **{together / alone:.1f}** "
        f"| {collector:,.0f} | **{together / collector:.2f}** |"
    )


if __name__ == "__main__":
    main()
