"""Training loops: behavior compression (Alg. 1), PGPE (one search or many) on TorchRL's Trainer.

``PGPELoss`` and ``episode_returns`` (:mod:`torchrl_opc.objectives`),
``policy_dataset`` and ``DistinctRandomSampler`` (:mod:`torchrl_opc.data`) are
importable here too, for one release, with a ``DeprecationWarning``.
"""

import importlib
import warnings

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

_MOVED = {
    "PGPELoss": "torchrl_opc.objectives",
    "episode_returns": "torchrl_opc.objectives",
    "policy_dataset": "torchrl_opc.data",
    "DistinctRandomSampler": "torchrl_opc.data",
}


def __getattr__(name: str):
    """The deprecated aliases of ``_MOVED``: each warns and gives its module's object."""
    if name not in _MOVED:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    warnings.warn(
        f"torchrl_opc.trainers.{name} is deprecated: import it from {_MOVED[name]} "
        "(the alias goes in the next release).",
        DeprecationWarning,
        stacklevel=2,
    )
    return getattr(importlib.import_module(_MOVED[name]), name)
