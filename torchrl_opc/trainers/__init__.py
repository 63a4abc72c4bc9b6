"""Training loops: behavior compression (Alg. 1), PGPE (one search or many) on TorchRL's Trainer."""

from torchrl_opc.trainers.compression import CompressionTrainer, coverage_iterations
from torchrl_opc.trainers.pgpe import (
    PGPEOptimizationStepper,
    PGPEPopulationHook,
    PGPETrainer,
    evaluate_latents,
    latent_warm_start,
)
from torchrl_opc.trainers.searches import PGPESearchLoss, PGPESearchStepper, PGPESearchTrainer

__all__ = [
    "CompressionTrainer",
    "PGPEOptimizationStepper",
    "PGPEPopulationHook",
    "PGPESearchLoss",
    "PGPESearchStepper",
    "PGPESearchTrainer",
    "PGPETrainer",
    "coverage_iterations",
    "evaluate_latents",
    "latent_warm_start",
]
