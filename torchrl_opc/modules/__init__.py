"""Neural modules: the paper's policies and populations of them."""

from torchrl_opc.modules.policy import PolicyMLP, PolicyPopulation, PolicySpec

__all__ = ["PolicyMLP", "PolicyPopulation", "PolicySpec"]
