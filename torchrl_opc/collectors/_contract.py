"""What every collector of the package owes TorchRL's collector contract, in one place.

Not part of the package's API. TorchRL's ``BaseCollector`` reports
``stats()`` from counters its subclasses feed, syncs policy weights through
``update_policy_weights_`` (whose fallback a collector running its policy in
its own process provides) and takes ``set_seed(seed, static_seed)``.
"""

from __future__ import annotations

from collections.abc import Mapping

from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.collectors import BaseCollector

__all__ = ["record_batch", "update_local_policy"]


def record_batch(collector: BaseCollector, frames: int, trajectories: int) -> None:
    """Count a yielded batch of finished trajectories in TorchRL's ``stats()``.

    ``frames`` valid env steps, all of ``trajectories`` ended episodes (every
    batch of these collectors holds whole episodes only).
    """
    collector._frames += frames
    collector._iter += 1
    collector._record_stepped_frames(frames)
    collector._record_pending_trajectory_frames(frames)  # stepped, then completed at once
    collector._record_trajectory_completion(frames, trajectories)


def update_local_policy(
    policy: nn.Module, policy_or_weights: TensorDictBase | Mapping | nn.Module | None
) -> None:
    """TorchRL's ``update_policy_weights_`` for a policy living in the collector's process.

    ``None``: nothing to do (the collector calls the very module the trainer
    updates). Weights (a TensorDict or a mapping of the policy's parameter and
    buffer names, or a module of the same structure) are copied into the
    policy in place.

    Raises:
        ValueError: if the weights do not have the policy's entries and shapes.
    """
    if policy_or_weights is None:
        return
    target = TensorDict.from_module(policy)
    if isinstance(policy_or_weights, nn.Module):
        weights = TensorDict.from_module(policy_or_weights)
    elif isinstance(policy_or_weights, TensorDictBase):
        weights = policy_or_weights
    elif isinstance(policy_or_weights, Mapping):
        weights = TensorDict(dict(policy_or_weights)).unflatten_keys(".")
    else:
        raise TypeError(
            "policy_or_weights must be None, a TensorDict, a mapping or a module, got "
            f"{type(policy_or_weights).__name__}."
        )
    expected = {k: v.shape for k, v in target.items(True, True)}
    found = {k: v.shape for k, v in weights.items(True, True)}
    if expected != found:
        raise ValueError(
            f"the weights must have the policy's entries and shapes {expected}, got {found}."
        )
    target.data.update_(weights.data)
