"""Validation shared by the envs: per-slot seeds and task names."""

from __future__ import annotations

import numpy as np
import torch


def check_seeds(seeds: object, num_reset: int) -> np.ndarray:
    """``seeds`` as an int64 array of one non-negative seed per reset slot.

    Args:
        seeds: a sequence, array or integer tensor of ``num_reset`` seeds.
        num_reset: the number of slots being reset.

    Raises:
        TypeError: if ``seeds`` is not integer-valued.
        ValueError: if it does not hold one seed in ``[0, 2**63)`` per reset slot.
    """
    if isinstance(seeds, torch.Tensor):
        seeds = seeds.detach().cpu().numpy()
    array = np.asarray(seeds)
    if array.dtype == bool or not np.issubdtype(array.dtype, np.integer):
        raise TypeError(f"seeds must be integers, got an array of {array.dtype}.")
    array = array.astype(np.int64).reshape(-1)
    if array.size != num_reset:
        raise ValueError(
            f"seeds must hold one seed per reset slot ({num_reset}), got {array.size}."
        )
    if array.size and array.min() < 0:
        raise ValueError(f"seeds must be non-negative, got {int(array.min())}.")
    return array


def check_env_task(env_name: str, task: str | None, tasks: object) -> None:
    """Refuse a ``task`` that is neither ``None`` (reward-free) nor one of ``tasks``."""
    if task is not None and task not in tasks:
        raise ValueError(
            f"Unknown {env_name} task {task!r}: expected None (reward-free) "
            f"or one of {list(tasks)}."
        )
