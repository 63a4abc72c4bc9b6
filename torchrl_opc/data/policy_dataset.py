"""The policy dataset of Alg. 1: one item per policy, and its mini-batch sampler.

* :func:`policy_dataset`: one TensorDict item per policy, its parameters and
  its stored trajectories (the input of the compression losses);
* :class:`DistinctRandomSampler`: a TorchRL sampler of ``P`` distinct policies
  per mini-batch, as Alg. 1 samples them.
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict
from torchrl.data import RandomSampler

from torchrl_opc._io import tensor_digest
from torchrl_opc.data.trajectory_store import MASK_KEY, TrajectoryStore

__all__ = ["DistinctRandomSampler", "policy_dataset"]


class DistinctRandomSampler(RandomSampler):
    """Uniform mini-batches of *distinct* items, drawn independently batch after batch.

    Each batch is a uniformly random subset of ``batch_size`` of the storage's
    items (``torch.randperm``, with the replay buffer's generator), as Alg. 1
    samples ``P`` policies: no policy twice in one batch, and batches
    independent of each other, so :func:`coverage_iterations` holds as stated.
    (TorchRL's ``RandomSampler`` draws with replacement inside a batch, and its
    ``SamplerWithoutReplacement`` walks through epochs.)

    Examples:
        >>> import torch
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> from torchrl_opc.data import DistinctRandomSampler
        >>> rb = ReplayBuffer(
        ...     storage=LazyTensorStorage(6), sampler=DistinctRandomSampler(), batch_size=6
        ... )
        >>> _ = rb.extend(torch.arange(6))
        >>> sorted(rb.sample().tolist())
        [0, 1, 2, 3, 4, 5]
    """

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        """``batch_size`` distinct indices, uniformly at random."""
        if batch_size > len(storage):
            raise ValueError(
                f"batch_size ({batch_size}) must not exceed the {len(storage)} stored items."
            )
        generator = getattr(storage, "_rng", None)
        return torch.randperm(len(storage), generator=generator)[:batch_size], {}


def policy_dataset(params: torch.Tensor, store: TrajectoryStore) -> TensorDict:
    """One item per policy: its flat parameters and its stored trajectories.

    The trajectories' observations and actions are padded in memory from the
    store's valid steps (:meth:`~torchrl_opc.data.TrajectoryStore.trajectories`):
    a Hopper dataset of 2,500 long-lived policies with 20 trajectories of 1,000
    steps takes about 2.8 GB.

    ``params`` is checked against what the store's ``meta.json`` records of
    the population it was collected with (``num_policies``, ``num_params`` and
    ``population_sha1``, the SHA-1 of the float32 parameters): the parameters of
    another population, the same policies in another order, or too few or too
    many are refused, since each trajectory would be paired with the wrong
    policy.

    Args:
        params: ``[M, num_params]`` parameters of the policies the store holds, in
            the store's policy order.
        store: a complete :class:`~torchrl_opc.data.TrajectoryStore`.

    Returns:
        A ``TensorDict`` of batch size ``[M]`` with ``params`` ``[M, num_params]``
        and ``observation``, ``action``, ``("collector", "mask")`` ``[M, n, T, ...]``: the input
        of :class:`~torchrl_opc.objectives.OccupancyKLLoss` and
        :class:`~torchrl_opc.objectives.ActionKLLoss`.

    Raises:
        ValueError: if ``params`` is not a finite float ``[M, num_params]``
            tensor of the store's population, in its order (the message says
            what differs).
    """
    if not isinstance(params, torch.Tensor) or not params.is_floating_point():
        raise ValueError(
            "params must be a float tensor [M, num_params] (the store's policies), got "
            f"{getattr(params, 'dtype', type(params).__name__)}."
        )
    meta = getattr(store, "meta", None)
    meta = meta if isinstance(meta, dict) else {}
    where = f"the store in {str(store.path)!r}" if hasattr(store, "path") else "the store"
    expected_count = meta.get("num_policies")
    if params.ndim == 2 and isinstance(expected_count, int) and params.shape[0] != expected_count:
        raise ValueError(
            f"params must be [M={expected_count}, num_params] (the store's policies): "
            f"{where} was collected with {expected_count} policies, got params of "
            f"{params.shape[0]} ({list(params.shape)})."
        )
    expected_params = meta.get("num_params")
    if params.ndim == 2 and isinstance(expected_params, int) and params.shape[1] != expected_params:
        raise ValueError(
            f"params must be [M, num_params={expected_params}]: {where} was collected with "
            f"policies of {expected_params} parameters, got {params.shape[1]} "
            f"({list(params.shape)}): the params of another architecture or env."
        )
    stride = meta.get("downsample", 1)
    if stride != 1:
        warnings.warn(
            f"{where} keeps every {stride}-th step only: OccupancyKLLoss's trajectory "
            "likelihoods would then sum the kept steps, a different estimator. Collect with "
            "downsample=1 and thin the particles with OccupancyKLLoss(particle_stride=...).",
            stacklevel=2,
        )
    steps = store.trajectories(["observation", "action"])  # [M, n, T], padded in memory
    if params.ndim != 2 or params.shape[0] != steps.shape[0]:
        raise ValueError(
            f"params must be [M={steps.shape[0]}, num_params] (the store's policies), "
            f"got {list(params.shape)}."
        )
    expected_digest = meta.get("population_sha1")
    digest = tensor_digest(params.to(torch.float32), "sha1")
    if expected_digest is not None and digest != expected_digest:
        raise ValueError(
            f"params are not the policies {where} was collected with (population_sha1 "
            f"{expected_digest}, got {digest} for these {params.shape[0]} "
            "policies): they are another population, or the same policies in another order; "
            "pass the population the store was collected with, in its order."
        )
    finite = torch.isfinite(params).all(-1)
    if not finite.all():
        raise ValueError(
            "params must be finite, got NaN or infinite parameters in policy "
            f"{int((~finite).nonzero()[0, 0])}."
        )
    return TensorDict(
        {
            "params": params,
            "observation": steps["observation"],
            "action": steps["action"],
            MASK_KEY: steps[MASK_KEY],
        },
        batch_size=params.shape[:1],
    )
