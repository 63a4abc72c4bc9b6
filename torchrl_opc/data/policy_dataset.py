"""The policy dataset of Alg. 1: one item per policy, and its mini-batch sampler.

* :func:`policy_dataset`: one TensorDict item per policy, its parameters and
  its stored trajectories (the input of the compression losses);
* :class:`DistinctRandomSampler`: a TorchRL sampler of ``P`` distinct policies
  per mini-batch, as Alg. 1 samples them;
* :class:`DistinctPrioritizedSampler`: ``P`` distinct policies per mini-batch,
  drawn by priority (prioritized replay), with importance weights.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import RandomSampler
from torchrl.data.replay_buffers import Sampler

from torchrl_opc._checks import check_finite_float, check_positive_int
from torchrl_opc._io import safe_torch_load, tensor_digest, torch_save_atomic
from torchrl_opc.data.trajectory_store import MASK_KEY, TrajectoryStore

__all__ = ["DistinctPrioritizedSampler", "DistinctRandomSampler", "policy_dataset"]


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


class DistinctPrioritizedSampler(Sampler):
    """Mini-batches of *distinct* items drawn by priority, with importance weights.

    Prioritized replay (Schaul et al., 2016) as TorchRL's
    :class:`~torchrl.data.PrioritizedSampler` defines it (``alpha``, ``beta``,
    ``eps``, ``update_priority``, the ``"priority_weight"`` of each sampled
    item), drawing each batch without repeats as Alg. 1 samples policies (a
    policy twice in one batch would put particles at distance 0 in the
    neighbor search): successive draws without replacement
    (``torch.multinomial``, with the replay buffer's generator) with first-draw
    probabilities ``P(i) = p_i^alpha / sum_j p_j^alpha``, ``p_i = priority_i +
    eps``. An item whose priority was never updated counts at the largest
    priority given so far (prioritized replay's rule for new data; before any
    update, every item at 1: uniform draws), so every policy is drawn early.
    The weights are TorchRL's, ``(N P(i))^-beta`` divided by their largest
    value over the buffer (for a batch much smaller than the buffer, ``P(i)``
    is close to the item's inclusion probability over the batch size).

    The priorities are one dense float64 tensor, not TorchRL's segment trees:
    those live in TorchRL's C++ extension, which does not load with the torch
    this package pins (TorchRL 0.15 with torch 2.13: an undefined symbol, so
    ``PrioritizedSampler`` raises), and a dataset of a few thousand policies
    needs no tree (one draw reads every priority in microseconds).
    :meth:`state_dict` holds tensors and plain values only, so a trainer's
    checkpoint of it loads with ``torch.load(weights_only=True)``.

    Args:
        max_capacity: the number of items (the dataset's policies).
        alpha: the priority exponent (0: uniform draws, weights 1).
        beta: the importance-weight exponent (0: no correction, 1: full).
        eps: added to each priority, so none is 0.

    Examples:
        >>> import torch
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.data import DistinctPrioritizedSampler
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(4),
        ...     sampler=DistinctPrioritizedSampler(4, alpha=1.0, beta=1.0),
        ...     batch_size=2,
        ...     generator=torch.Generator().manual_seed(0),
        ... )
        >>> _ = rb.extend(TensorDict(x=torch.arange(4), batch_size=[4]))
        >>> rb.update_priority(torch.arange(4), torch.tensor([1.0, 1.0, 1.0, 97.0]))
        >>> batches = [rb.sample() for _ in range(100)]
        >>> sum(3 in batch["x"] for batch in batches)  # 3 is drawn first 97 % of the time
        100
        >>> all(len(set(batch["x"].tolist())) == 2 for batch in batches)
        True
        >>> batches[0]["x"], batches[0]["priority_weight"]  # (N P(i))^-beta / its largest
        (tensor([3, 2]), tensor([0.0103, 1.0000], dtype=torch.float64))
    """

    def __init__(self, max_capacity: int, alpha: float, beta: float, eps: float = 1e-8) -> None:
        super().__init__()
        self.max_capacity = check_positive_int("max_capacity", max_capacity)
        self.alpha = check_finite_float("alpha", alpha, non_negative=True)
        self.beta = check_finite_float("beta", beta, non_negative=True)
        self.eps = check_finite_float("eps", eps, non_negative=True)
        self._empty()

    def _empty(self) -> None:
        self._priorities = torch.zeros(self.max_capacity, dtype=torch.float64)
        self._updated = torch.zeros(self.max_capacity, dtype=torch.bool)

    @torch.no_grad()
    def update_priority(
        self, index: int | torch.Tensor, priority: float | torch.Tensor, *, storage=None
    ) -> None:
        """Set the priorities of the items ``index`` (finite, ``>= 0``)."""
        index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        priority = torch.as_tensor(priority, dtype=torch.float64).detach().cpu()
        priority = priority.expand(index.shape) if priority.numel() == 1 else priority.reshape(-1)
        if priority.shape != index.shape:
            raise ValueError(
                f"priority must be one value or one per index ({len(index)}), "
                f"got {list(priority.shape)}."
            )
        if not bool(torch.isfinite(priority).all()) or bool((priority < 0).any()):
            raise ValueError(f"priority must be finite and >= 0, got {priority.tolist()}.")
        if len(index) and (int(index.min()) < 0 or int(index.max()) >= self.max_capacity):
            raise ValueError(f"index must lie in [0, {self.max_capacity}), got {index.tolist()}.")
        self._priorities[index] = priority
        self._updated[index] = True

    @property
    def default_priority(self) -> float:
        """The priority of an item never updated: the largest given so far (1 before any)."""
        return float(self._priorities[self._updated].max()) if self._updated.any() else 1.0

    def probabilities(self, num_items: int) -> torch.Tensor:
        """``[num_items]`` float64: each item's first-draw probability ``P(i)``."""
        raw = torch.where(
            self._updated[:num_items], self._priorities[:num_items], self.default_priority
        )
        mass = (raw + self.eps).pow(self.alpha)
        return mass / mass.sum()

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        """``batch_size`` distinct indices by priority, and their ``priority_weight``."""
        if not 0 < len(storage) <= self.max_capacity:
            raise ValueError(
                f"the storage must hold 1 to max_capacity={self.max_capacity} items, "
                f"got {len(storage)}."
            )
        if batch_size > len(storage):
            raise ValueError(
                f"batch_size ({batch_size}) must not exceed the {len(storage)} stored items."
            )
        probabilities = self.probabilities(len(storage))
        generator = getattr(storage, "_rng", None)
        index = torch.multinomial(probabilities, batch_size, replacement=False, generator=generator)
        weight = (probabilities[index] / probabilities.min()).pow(-self.beta)
        return index, {"priority_weight": weight}

    def state_dict(self) -> dict:
        """The exponents and the priorities (tensors and plain values only)."""
        return {
            "alpha": self.alpha,
            "beta": self.beta,
            "eps": self.eps,
            "priorities": self._priorities.clone(),
            "updated": self._updated.clone(),
        }

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore a :meth:`state_dict` of a sampler of the same capacity and exponents."""
        state_dict = state_dict if isinstance(state_dict, dict) else {}

        def fits(key: str, mine: object) -> bool:
            theirs = state_dict.get(key)
            if not isinstance(mine, torch.Tensor):
                return theirs == mine
            return (
                isinstance(theirs, torch.Tensor)
                and theirs.shape == mine.shape
                and theirs.dtype == mine.dtype
            )

        problems = [key for key, mine in self.state_dict().items() if not fits(key, mine)]
        if problems:
            raise ValueError(
                f"the sampler state does not fit this sampler (alpha={self.alpha}, "
                f"beta={self.beta}, eps={self.eps}, {self.max_capacity} items): "
                f"{', '.join(problems)} differ."
            )
        self.update_priority(torch.arange(self.max_capacity), state_dict["priorities"])
        self._updated.copy_(state_dict["updated"])

    def dumps(self, path) -> None:
        """Write :meth:`state_dict` to ``path/sampler.pt`` atomically (tensors, plain values)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch_save_atomic(path / "sampler.pt", self.state_dict())

    def loads(self, path) -> None:
        """Read what :meth:`dumps` wrote (``weights_only``: nothing is unpickled)."""
        file = Path(path) / "sampler.pt"
        self.load_state_dict(safe_torch_load(file, "a DistinctPrioritizedSampler state"))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(alpha={self.alpha}, beta={self.beta}, eps={self.eps})"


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
