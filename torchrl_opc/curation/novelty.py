"""The APC novelty score (eq. 2): k-nearest-neighbor distance in action space.

APC (Tenedini et al., 2025) scores a policy by its mean divergence to its
``k_n`` nearest policies, comparing their immediate actions on a fixed set of
sampled states; the paper's baseline (App. F.1) uses the Euclidean distance
between the deterministic (mean) actions on all the states, concatenated. For
Gaussian policies sharing one fixed standard deviation ``sigma`` that distance is
the eq. 2 KL up to a monotone map (``KL = |mu - mu'|^2 / (2 sigma^2)``), so the
neighbors are the same.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_opc._checks import check_positive_int, check_seed
from torchrl_opc.modules.policy import PolicyPopulation

__all__ = ["DEFAULT_NUM_NEIGHBORS", "action_novelty", "knn_novelty", "sample_states"]

DEFAULT_NUM_NEIGHBORS = 15
"""``k_n`` by default: the customary novelty-search value (Lehman & Stanley, 2011)."""


def knn_novelty(
    features: torch.Tensor,
    k: int = DEFAULT_NUM_NEIGHBORS,
    *,
    metric: str = "euclidean",
    n_jobs: int | None = None,
) -> torch.Tensor:
    """Eq. 2: each point's mean distance to its ``k`` nearest other points.

    The neighbors come from scikit-learn's ``NearestNeighbors`` (a k-d or
    ball tree in few dimensions, blocked BLAS distances otherwise). A point is
    never its own neighbor; exact duplicates of it are (at distance 0).

    Args:
        features: ``[M, F]`` one row per policy.
        k: ``k_n``, neighbors averaged (``1 <= k < M``).
        metric: any metric name ``sklearn.neighbors.NearestNeighbors`` accepts
            (``"euclidean"``, ``"manhattan"``, ``"chebyshev"``, ``"cosine"``, ...).
        n_jobs: parallel jobs of the neighbor search (scikit-learn's meaning).

    Returns:
        ``[M]`` float64 novelty scores.

    Examples:
        >>> import torch
        >>> from torchrl_opc.curation import knn_novelty
        >>> knn_novelty(torch.tensor([[0.0], [1.0], [3.0]]), k=1).tolist()
        [1.0, 1.0, 2.0]
    """
    from sklearn.neighbors import VALID_METRICS, NearestNeighbors

    if not isinstance(features, torch.Tensor):
        raise TypeError(f"features must be a torch.Tensor, got {type(features).__name__}.")
    if features.ndim != 2 or not features.is_floating_point():
        raise ValueError(
            f"features must be a float tensor [M, F], got {features.dtype} {list(features.shape)}."
        )
    if not torch.isfinite(features).all():
        raise ValueError("features must be finite.")
    check_positive_int("k", k)
    if k >= len(features):
        raise ValueError(f"k must be smaller than the {len(features)} policies, got {k}.")
    known = set(VALID_METRICS["brute"]) | set(VALID_METRICS["ball_tree"])
    if not isinstance(metric, str) or metric not in known:
        raise ValueError(f"metric must be one of {sorted(known)}, got {metric!r}.")
    data = features.detach().cpu().numpy()
    search = NearestNeighbors(n_neighbors=k, metric=metric, n_jobs=n_jobs).fit(data)
    distances, _ = search.kneighbors()  # X=None: each point's neighbors other than itself
    return torch.from_numpy(distances.astype(np.float64).mean(1))


def action_novelty(
    population: PolicyPopulation,
    states: torch.Tensor,
    *,
    k: int = DEFAULT_NUM_NEIGHBORS,
    metric: str = "euclidean",
    batch_size: int = 4096,
    n_jobs: int | None = None,
) -> torch.Tensor:
    """The APC score (eq. 2) of every policy, from its mean actions on shared states.

    Each policy is the vector of its deterministic actions on all ``states``
    (``[B * action_dim]``); its score is the mean ``metric`` distance to its
    ``k`` nearest policies (:func:`knn_novelty`).

    Args:
        population: the ``M`` policies.
        states: ``[B, obs_dim]`` states every policy acts on (e.g. from
            :func:`sample_states`).
        k: ``k_n`` (default :data:`DEFAULT_NUM_NEIGHBORS`).
        metric: distance between action vectors (default Euclidean, as App. F.1).
        batch_size: policies evaluated at once.
        n_jobs: parallel jobs of the neighbor search.

    Returns:
        ``[M]`` float64 novelty scores.

    Examples:
        >>> import torch
        >>> from torchrl_opc.curation import action_novelty
        >>> from torchrl_opc.modules import PolicyPopulation, PolicySpec
        >>> gen = torch.Generator().manual_seed(0)
        >>> pop = PolicyPopulation.uniform(PolicySpec.for_env("reacher"), 20, generator=gen)
        >>> states = torch.rand(8, 6, generator=gen) * 2 - 1
        >>> action_novelty(pop, states, k=3).shape
        torch.Size([20])
    """
    if not isinstance(population, PolicyPopulation):
        raise TypeError(f"population must be a PolicyPopulation, got {type(population).__name__}.")
    if not isinstance(states, torch.Tensor):
        raise TypeError(f"states must be a torch.Tensor, got {type(states).__name__}.")
    if states.ndim != 2 or states.shape[-1] != population.policy_spec.obs_dim or not len(states):
        raise ValueError(
            f"states must have shape [B, {population.policy_spec.obs_dim}] with B >= 1, "
            f"got {list(states.shape)}."
        )
    check_positive_int("batch_size", batch_size)
    chunks = []
    with torch.no_grad():
        for start in range(0, len(population), batch_size):
            sub = population[torch.arange(start, min(start + batch_size, len(population)))]
            chunks.append(sub.mean_action(states).flatten(1).float())
    return knn_novelty(torch.cat(chunks), k, metric=metric, n_jobs=n_jobs)


def sample_states(
    trajectories: TensorDictBase,
    num_states: int,
    *,
    seed: int = 0,
    observation_key: str | tuple[str, ...] = "observation",
    mask_key: str | tuple[str, ...] = ("collector", "mask"),
) -> torch.Tensor:
    """States of valid steps drawn uniformly, without replacement, from trajectories.

    Args:
        trajectories: any batch shape, with ``observation_key`` ``[..., d]`` and
            the boolean ``mask_key`` of valid steps ``[...]``.
        num_states: steps to draw (all valid ones if there are fewer).
        seed: seed of the draw.
        observation_key: key of the states.
        mask_key: key of the valid-step mask.

    Returns:
        ``[num_states, d]`` states.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.curation import sample_states
        >>> td = TensorDict(
        ...     {
        ...         "observation": torch.randn(3, 2, 10, 4),
        ...         ("collector", "mask"): torch.ones(3, 2, 10, dtype=bool),
        ...     },
        ...     batch_size=[3, 2, 10],
        ... )
        >>> sample_states(td, 5).shape
        torch.Size([5, 4])
    """
    if not isinstance(trajectories, TensorDictBase):
        raise TypeError(f"trajectories must be a TensorDict, got {type(trajectories).__name__}.")
    check_positive_int("num_states", num_states)
    seed = check_seed("seed", seed)
    obs, mask = trajectories.get(observation_key), trajectories.get(mask_key)
    if mask.dtype != torch.bool or mask.shape != obs.shape[:-1]:
        raise ValueError(
            f"trajectories[{mask_key!r}] must be a boolean tensor of shape "
            f"{list(obs.shape[:-1])}, got {mask.dtype} {list(mask.shape)}."
        )
    flat_mask = mask.reshape(-1)
    num_valid = int(flat_mask.sum())
    if not num_valid:
        raise ValueError(f"trajectories[{mask_key!r}] has no valid step.")
    gen = torch.Generator().manual_seed(seed)
    if num_valid <= 4 * num_states:
        picked = flat_mask.nonzero().squeeze(-1)
    else:  # rejection sampling: no index list of every valid step (Hopper pads to 1,000)
        picked = torch.empty(0, dtype=torch.long)
        draws = 2 * num_states * flat_mask.numel() // num_valid + 16
        while len(picked) < num_states:
            candidates = torch.randint(flat_mask.numel(), (draws,), generator=gen)
            picked = torch.unique(torch.cat([picked, candidates[flat_mask[candidates]]]))
    pick = picked[torch.randperm(len(picked), generator=gen)[:num_states]]
    return obs[torch.unravel_index(pick, mask.shape)]
