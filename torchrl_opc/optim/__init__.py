"""Latent behavior optimization: PGPE (Sec. 3 eq. 4)."""

from torchrl_opc.optim.pgpe import PGPE, PGPESet, fitness_shaping, pgpe_gradients

__all__ = ["PGPE", "PGPESet", "fitness_shaping", "pgpe_gradients"]
