"""Collectors: rolling out whole policy populations."""

from torchrl_opc.collectors.generations import GenerationCollector
from torchrl_opc.collectors.population import PolicyPopulationCollector
from torchrl_opc.collectors.rollouts import rollout_population, trajectory_seed
from torchrl_opc.collectors.searches import Search, SearchCollector, evaluation_seed

__all__ = [
    "GenerationCollector",
    "PolicyPopulationCollector",
    "Search",
    "SearchCollector",
    "evaluation_seed",
    "rollout_population",
    "trajectory_seed",
]
