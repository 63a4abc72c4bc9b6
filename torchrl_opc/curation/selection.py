"""Keep the top-scoring policies: the curated dataset ``D_Theta`` (Sec. 4, App. E)."""

from __future__ import annotations

import math
from numbers import Real

import torch
from tensordict import TensorDictBase

__all__ = ["select_top"]


def select_top(scores: torch.Tensor | TensorDictBase, fraction: float = 0.05) -> torch.Tensor:
    """Indices of the ``ceil(fraction * M)`` best-scoring policies, best first.

    The paper keeps the top 5 % of 50,000 policies (App. E). Ties are broken
    by the lower policy index, so the selection is deterministic; at least one
    policy is always kept.

    Args:
        scores: ``[M]`` scores (higher is better), or a TensorDict with a
            ``"score"`` entry (as :func:`~torchrl_opc.curation.occupancy_uniqueness`
            returns).
        fraction: share of the policies to keep, in ``(0, 1]``.

    Returns:
        ``[ceil(fraction * M)]`` int64 indices, by decreasing score.

    Examples:
        >>> import torch
        >>> from torchrl_opc.curation import select_top
        >>> select_top(torch.tensor([0.1, 3.0, 2.0, 3.0]), fraction=0.5).tolist()
        [1, 3]
    """
    if isinstance(scores, TensorDictBase):
        if "score" not in scores.keys():
            raise ValueError("scores is a TensorDict without a 'score' entry.")
        scores = scores["score"]
    if not isinstance(scores, torch.Tensor):
        raise TypeError(f"scores must be a torch.Tensor, got {type(scores).__name__}.")
    if scores.ndim != 1 or not len(scores) or scores.dtype == torch.bool:
        raise ValueError(
            f"scores must be a non-empty 1-D numeric tensor, got {scores.dtype} "
            f"{list(scores.shape)}."
        )
    if scores.is_floating_point() and torch.isnan(scores).any():
        raise ValueError("scores must not contain NaN.")
    if isinstance(fraction, bool) or not isinstance(fraction, Real):
        raise TypeError(f"fraction must be a real number, got {type(fraction).__name__}.")
    if not 0 < fraction <= 1:  # also rejects NaN
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}.")
    # round first: 0.05 * 50_000 is 2500.0000000000005 in floating point
    count = max(1, math.ceil(round(float(fraction) * len(scores), 9)))
    order = torch.sort(scores, descending=True, stable=True).indices
    return order[:count]
