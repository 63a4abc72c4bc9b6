"""Neural modules: policies, populations of them, the autoencoder, the latent-code actor."""

from torchrl_opc.modules.autoencoder import PolicyAutoencoder
from torchrl_opc.modules.latent_actor import LatentDecoderActor
from torchrl_opc.modules.policy import PolicyMLP, PolicyPopulation, PolicySpec

__all__ = ["LatentDecoderActor", "PolicyAutoencoder", "PolicyMLP", "PolicyPopulation", "PolicySpec"]
