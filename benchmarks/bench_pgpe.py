"""PGPE's own overhead per generation against a whole hopper generation.

A generation of :class:`~torchrl_opc.trainers.PGPETrainer` on hopper (popsize 8,
latent_dim = 8, one episode per solution through the ``GenerationCollector``) is
timed end to end; PGPE's own work per generation (``ask``, the decode of the
codes into policies by ``LatentDecoderActor.set_latent``, the surrogate loss,
its backward and both optimizer steps) is timed on its own over many
generations. The target: under 5 % of the generation's wall time.

    python benchmarks/bench_pgpe.py
"""

import argparse
import time

import torch

from torchrl_opc.envs import make_env
from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicySpec
from torchrl_opc.optim import PGPE
from torchrl_opc.trainers import PGPETrainer


def overhead_per_generation(spec: PolicySpec, latent_dim: int, popsize: int, reps: int) -> float:
    """Seconds of ask + decode + tell per generation, without any env step."""
    actor = LatentDecoderActor(PolicyAutoencoder(spec.num_params, latent_dim), spec)
    pgpe = PGPE(latent_dim, popsize, seed=0)
    fitness = torch.randn(reps, popsize, generator=torch.Generator().manual_seed(0))
    start = time.perf_counter()
    for rep in range(reps):
        actor.set_latent(pgpe.ask())
        pgpe.tell(fitness[rep])
    return (time.perf_counter() - start) / reps


def generation_time(spec: PolicySpec, latent_dim: int, popsize: int, generations: int) -> float:
    """Seconds per generation of a PGPETrainer on hopper ``forward``."""
    torch.manual_seed(0)
    actor = LatentDecoderActor(PolicyAutoencoder(spec.num_params, latent_dim), spec)
    trainer = PGPETrainer(
        PGPE(latent_dim, popsize, seed=0),
        actor,
        make_env("hopper", "forward", num_envs=popsize, seed=0),
        generations=generations,
        max_steps=1000,
        progress_bar=False,
    )
    start = time.perf_counter()
    trainer.train()
    return (time.perf_counter() - start) / generations


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--latent-dim", type=int, default=8)
    parser.add_argument("--popsize", type=int, default=8)
    parser.add_argument("--generations", type=int, default=5)
    parser.add_argument("--reps", type=int, default=200)
    args = parser.parse_args()
    spec = PolicySpec.for_env("hopper")
    own = overhead_per_generation(spec, args.latent_dim, args.popsize, args.reps)
    whole = generation_time(spec, args.latent_dim, args.popsize, args.generations)
    print(
        f"hopper, latent_dim = {args.latent_dim}, popsize {args.popsize}: PGPE's own work "
        f"{own * 1e3:.2f} ms per generation, a whole generation {whole:.2f} s: "
        f"{100 * own / whole:.2f} % (target < 5 %)"
    )


if __name__ == "__main__":
    main()
