"""Collectors: rolling out whole policy populations."""

from torchrl_opc.collectors.population import PolicyPopulationCollector, rollout_population

__all__ = ["PolicyPopulationCollector", "rollout_population"]
