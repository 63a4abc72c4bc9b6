"""Collectors: rolling out whole policy populations."""

from torchrl_opc.collectors.generations import GenerationCollector
from torchrl_opc.collectors.population import (
    PolicyPopulationCollector,
    rollout_population,
    trajectory_seed,
)

__all__ = [
    "GenerationCollector",
    "PolicyPopulationCollector",
    "rollout_population",
    "trajectory_seed",
]
