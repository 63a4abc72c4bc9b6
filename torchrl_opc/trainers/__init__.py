"""Training loops: latent behavior compression (Alg. 1)."""

from torchrl_opc.trainers.compression import (
    CompressionTrainer,
    coverage_iterations,
    policy_dataset,
)

__all__ = ["CompressionTrainer", "coverage_iterations", "policy_dataset"]
