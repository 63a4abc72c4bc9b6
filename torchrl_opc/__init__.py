"""torchrl_opc: Occupancy-based Policy Compression, TorchRL-native."""

from torchrl_opc.modules import PolicyAutoencoder, PolicyMLP, PolicyPopulation, PolicySpec

__version__ = "0.1.0"

__all__ = ["PolicyAutoencoder", "PolicyMLP", "PolicyPopulation", "PolicySpec", "__version__"]
