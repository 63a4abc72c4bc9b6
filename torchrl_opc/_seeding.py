"""Seeds derived from a seed and integer keys, independent of how work is batched."""

from __future__ import annotations

import numpy as np

__all__ = ["derive_seed"]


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
