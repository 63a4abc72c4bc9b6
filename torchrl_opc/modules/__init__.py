"""Neural modules: the paper's policies, populations of them, and the policy autoencoder."""

from torchrl_opc.modules.autoencoder import PolicyAutoencoder
from torchrl_opc.modules.policy import PolicyMLP, PolicyPopulation, PolicySpec

__all__ = ["PolicyAutoencoder", "PolicyMLP", "PolicyPopulation", "PolicySpec"]
