"""Training loops: behavior compression (Alg. 1), PGPE (one search or many) on TorchRL's Trainer.

``PGPELoss`` and ``episode_returns`` are :mod:`torchrl_opc.objectives`'s, importable here too.
"""

from torchrl_opc.trainers.compression import (
    CompressionTrainer,
    DistinctRandomSampler,
    coverage_iterations,
    policy_dataset,
)
from torchrl_opc.trainers.pgpe import (
    PGPELoss,
    PGPEOptimizationStepper,
    PGPEPopulationHook,
    PGPETrainer,
    episode_returns,
    evaluate_latents,
    latent_warm_start,
)
from torchrl_opc.trainers.searches import PGPESearchLoss, PGPESearchStepper, PGPESearchTrainer

__all__ = [
    "CompressionTrainer",
    "DistinctRandomSampler",
    "PGPELoss",
    "PGPEOptimizationStepper",
    "PGPEPopulationHook",
    "PGPESearchLoss",
    "PGPESearchStepper",
    "PGPESearchTrainer",
    "PGPETrainer",
    "coverage_iterations",
    "evaluate_latents",
    "episode_returns",
    "latent_warm_start",
    "policy_dataset",
]
