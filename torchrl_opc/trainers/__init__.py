"""Training loops: latent behavior compression (Alg. 1) and PGPE on TorchRL's Trainer."""

from torchrl_opc.trainers.compression import (
    CompressionTrainer,
    DistinctRandomSampler,
    coverage_iterations,
    policy_dataset,
)
from torchrl_opc.trainers.pgpe import (
    PGPELoss,
    PGPEPopulationHook,
    PGPETrainer,
    episode_returns,
    evaluate_latents,
    latent_warm_start,
)

__all__ = [
    "CompressionTrainer",
    "DistinctRandomSampler",
    "PGPELoss",
    "PGPEPopulationHook",
    "PGPETrainer",
    "coverage_iterations",
    "evaluate_latents",
    "episode_returns",
    "latent_warm_start",
    "policy_dataset",
]
