"""Compression speed: one Alg. 1 iteration, neighbor search reused against redone per step.

For reacher-, mountain_car- and hopper-size mini-batches (P = 5 policies, 20
full-length trajectories each, k = 30, the default fixed-kernel likelihood,
mountain_car particles every 10th state, the curated OPC policies of
``runs/curation`` when that folder exists, random policies otherwise), it times
one iteration of :class:`~torchrl_opc.trainers.CompressionTrainer`
(``prepare``: the neighbor search and the original policies' likelihoods once,
then ``I`` weighted gradient steps) against the plain way (every step
searching the neighbors and scoring the originals again), averaged over
``--batches`` different mini-batches, and extrapolates the paper-scale training
(2,500 policies, coverage 0.99: 2,301 iterations).

With ``--likelihood-strides``, the iteration (with ``prepare``) is also timed
at each likelihood stride (the loss scores every s-th valid step), as a ratio
against stride 1 in the same run.

    python benchmarks/bench_compression.py
    python benchmarks/bench_compression.py --inner-steps 10 --action-std policy
    python benchmarks/bench_compression.py --likelihood-strides 1 4 10 30
"""

import argparse
import functools
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import CuratedDataset
from torchrl_opc.data import MASK_KEY, policy_dataset
from torchrl_opc.modules import PolicyAutoencoder, PolicyPopulation, PolicySpec
from torchrl_opc.objectives import OccupancyKLLoss
from torchrl_opc.trainers import CompressionTrainer, coverage_iterations

PARTICLE_STRIDE = {"mountain_car": 10}  # as sota-implementations/compression/config.yaml


def benchmark_data(env_name: str, num_policies: int, seed: int = 0):
    """Policies (curated when available) and 20 trajectories each, as a policy dataset."""
    spec = PolicySpec.for_env(env_name)
    curated = Path("runs/curation") / env_name / "curated_OPC"
    if (curated / "meta.json").is_file():
        population, source = CuratedDataset.load(curated).population(spec)[:num_policies], "curated"
    else:
        gen = torch.Generator().manual_seed(seed)
        population, source = PolicyPopulation.uniform(spec, num_policies, generator=gen), "random"
    with tempfile.TemporaryDirectory(prefix="bench_compression_") as storage_dir:
        store = PolicyPopulationCollector(
            env_name,
            population,
            trajectories_per_policy=20,
            storage_dir=storage_dir,
            seed=seed,
            progress=False,
        ).collect()
        data = policy_dataset(population.params, store).to_tensordict()  # in memory
    return spec, data, source


def make_loss(
    spec: PolicySpec, data: TensorDict, env_name: str, action_std: str, likelihood_stride: int = 1
) -> OccupancyKLLoss:
    """The benchmarked loss, on the same initial autoencoder at every call (seed 0)."""
    torch.manual_seed(0)
    return OccupancyKLLoss(
        PolicyAutoencoder.from_dataset(data["params"], latent_dim=2),
        spec,
        k=30,
        action_std=action_std,
        particle_stride=PARTICLE_STRIDE.get(env_name, 1),
        likelihood_stride=likelihood_stride,
    )


def time_iterations(
    make_loss: Callable[[], OccupancyKLLoss],
    data: TensorDict,
    reuse: bool,
    batches: int,
    inner_steps: int,
) -> float:
    """Mean seconds per iteration of ``CompressionTrainer.train()``, the first one dropped.

    The trainer runs ``batches + 1`` iterations; a ``post_steps`` hook stamps the
    end of each, and the first (warm-up) iteration is left out. ``reuse=False``
    replaces the loss's ``prepare`` by the identity before the trainer is built
    (it registers ``prepare`` then), so every step redoes it all.
    """
    loss = make_loss()
    if not reuse:
        loss.prepare = lambda batch: batch
    trainer = CompressionTrainer(
        loss, data, batch_size=5, inner_steps=inner_steps, iterations=batches + 1, progress=False
    )
    stamps: list[float] = []
    trainer.register_op("post_steps", lambda: stamps.append(time.perf_counter()))
    trainer.train()
    return (stamps[-1] - stamps[0]) / batches


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["reacher", "mountain_car", "hopper"])
    parser.add_argument("--inner-steps", type=int, default=5)
    parser.add_argument("--action-std", default="fixed", choices=["fixed", "original", "policy"])
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--likelihood-strides", nargs="*", type=int, default=[])
    args = parser.parse_args()
    paper_iterations = coverage_iterations(2500, 5)
    for env_name in args.envs:
        spec, data, source = benchmark_data(env_name, 5 * (args.batches + 1))
        make = functools.partial(make_loss, spec, data, env_name, args.action_std)
        states = data[MASK_KEY].sum().item() / len(data) * 5
        reused = time_iterations(make, data, True, args.batches, args.inner_steps)
        plain = time_iterations(make, data, False, args.batches, args.inner_steps)
        print(
            f"{env_name} ({source} policies, ~{states:,.0f} states per batch, "
            f"I = {args.inner_steps}, {args.action_std}): {reused * 1e3:.0f} ms per iteration "
            f"with prepare, {plain * 1e3:.0f} ms redoing it at every step "
            f"({plain / reused:.2f}x); "
            f"paper scale ({paper_iterations} iterations): {paper_iterations * reused / 60:.1f} min"
        )
        for stride in args.likelihood_strides:
            strided = functools.partial(
                make_loss, spec, data, env_name, args.action_std, likelihood_stride=stride
            )
            seconds = time_iterations(strided, data, True, args.batches, args.inner_steps)
            print(
                f"  likelihood stride {stride}: {seconds * 1e3:.0f} ms per iteration, "
                f"{reused / seconds:.2f}x stride 1; paper scale "
                f"{paper_iterations * seconds / 60:.1f} min"
            )


if __name__ == "__main__":
    main()
