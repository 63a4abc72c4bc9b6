"""Seeds and weights that never touch torch's global RNG.

Seeds derived from a seed and integer keys, independent of how work is batched;
layer weights drawn from a ``torch.Generator``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

__all__ = ["derive_seed", "init_linear_layers_"]


def derive_seed(seed: int, *keys: int) -> int:
    """A 32-bit seed determined by ``seed`` and ``keys`` only (NumPy's ``SeedSequence``).

    Work split into chunks, slots or workers seeds each piece from its own
    keys (e.g. a policy id and a trajectory index), so the numbers do not
    depend on the split.

    Args:
        seed: the run's seed, a non-negative int.
        *keys: non-negative ints naming the piece of work.

    Examples:
        >>> from torchrl_opc._seeding import derive_seed
        >>> derive_seed(0, 3, 1) == derive_seed(0, 3, 1) != derive_seed(0, 1, 3)
        True
    """
    return int(np.random.SeedSequence([seed, *keys]).generate_state(1)[0])


def init_linear_layers_(module: nn.Module, generator: torch.Generator) -> nn.Module:
    """Redraw every ``nn.Linear`` of ``module`` as PyTorch initializes it, from ``generator``.

    PyTorch's default initialization (Kaiming-uniform weights with
    ``a = sqrt(5)``, biases uniform in ``+-1 / sqrt(fan_in)``), layer by layer in
    ``module.modules()`` order; from a generator seeded with ``s`` this gives the
    weights that constructing ``module`` right after ``torch.manual_seed(s)``
    gives, without touching the global RNG.

    Args:
        module: the module, changed in place.
        generator: the CPU generator the weights are drawn from.

    Returns:
        ``module``.

    Raises:
        TypeError: if ``module`` is not an ``nn.Module`` or ``generator`` not a
            ``torch.Generator``.

    Examples:
        >>> import torch
        >>> from torchrl_opc._seeding import init_linear_layers_
        >>> _ = torch.manual_seed(7)
        >>> reference = torch.nn.Linear(3, 2)
        >>> layer = init_linear_layers_(torch.nn.Linear(3, 2), torch.Generator().manual_seed(7))
        >>> torch.equal(layer.weight, reference.weight) and torch.equal(layer.bias, reference.bias)
        True
    """
    if not isinstance(module, nn.Module):
        raise TypeError(f"module must be an nn.Module, got {type(module).__name__}.")
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}.")
    with torch.no_grad():
        for layer in module.modules():
            if isinstance(layer, nn.Linear):
                nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=generator)
                if layer.bias is not None:
                    bound = 1 / math.sqrt(layer.in_features) if layer.in_features > 0 else 0
                    nn.init.uniform_(layer.bias, -bound, bound, generator=generator)
    return module
