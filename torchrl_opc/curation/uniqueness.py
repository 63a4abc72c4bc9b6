"""The OPC uniqueness score of each policy (eq. 5), estimated as in App. B.

``rho(theta_i) = H(d_i) + KL(d_i || d_Psi)``: policy ``i``'s contribution to the
entropy of the mixture occupancy, ``H(d_Psi) = mean_i rho(theta_i)`` (App. B.1).
Each occupancy ``d_i`` is a Gaussian mixture fitted to the policy's states
(:func:`~torchrl_opc.curation.fit_gmms`), ``d_Psi`` the uniform mixture of the
fitted mixtures of a reference subset (App. B.3), and both terms are Monte
Carlo averages over particles drawn from ``d_i`` (App. B.2).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_opc._checks import check_bool, check_positive_int, check_seed
from torchrl_opc._progress import progress_bar
from torchrl_opc._seeding import derive_seed
from torchrl_opc.collectors._ray import check_ray_options, run_in_order
from torchrl_opc.curation.gmm import (
    Backend,
    CovarianceType,
    _check_gmms,
    _log_density_coefficients,
    _quadratic_features,
    fit_gmms,
    gmm_log_prob,
    gmm_sample,
)
from torchrl_opc.data import TrajectoryStore

__all__ = ["DEFAULT_REFERENCE_SIZE", "occupancy_uniqueness", "uniqueness_from_gmms"]

DEFAULT_REFERENCE_SIZE = 256
RAY_SCORE_BLOCK = 1024  # policies per Ray scoring task
"""Policies in the reference mixture by default: ``KL <= log 256 = 5.5`` nats (App. B.3)."""


def _logsumexp_(x: torch.Tensor) -> torch.Tensor:
    """``logsumexp`` over the last dim, overwriting ``x``.

    Terms below ``e^-60`` times the largest are raised to it: a change below
    float64 resolution that avoids the slow path of ``exp`` on very negative
    inputs (far components). With the work done in place, ~2x faster than
    ``torch.logsumexp`` here.
    """
    top = x.amax(-1, keepdim=True)
    finite_top = top.clamp_min(torch.finfo(x.dtype).min)  # rows of -inf only stay -inf below
    out = x.sub_(finite_top).clamp_(min=-60.0).exp_().sum(-1).log_().add_(finite_top.squeeze(-1))
    return torch.where(top.squeeze(-1) == -math.inf, -math.inf, out)


def _reference_indices(
    reference: int | torch.Tensor | None, num: int, generator: torch.Generator
) -> torch.Tensor:
    """Sorted indices of the reference policies (a seeded uniform subset for an int)."""
    if reference is None:
        return torch.arange(num)
    if isinstance(reference, torch.Tensor):
        if reference.ndim != 1 or reference.is_floating_point() or reference.dtype == torch.bool:
            raise ValueError(
                f"reference must be a 1-D tensor of policy indices, got {reference.dtype} "
                f"{list(reference.shape)}."
            )
        idx = torch.unique(reference.long())  # sorted
        if len(idx) != len(reference) or not len(idx) or idx[0] < 0 or idx[-1] >= num:
            raise ValueError(
                f"reference must hold distinct policy indices in [0, {num}), got "
                f"{reference.tolist()[:10]}{'...' if len(reference) > 10 else ''}."
            )
        return idx
    if isinstance(reference, bool) or not isinstance(reference, int) or reference < 1:
        raise ValueError(
            f"reference must be a positive int, a tensor of indices or None, got {reference!r}."
        )
    if reference >= num:
        return torch.arange(num)
    return torch.randperm(num, generator=generator)[:reference].sort().values


def uniqueness_from_gmms(
    gmms: TensorDictBase,
    *,
    reference: int | torch.Tensor | None = DEFAULT_REFERENCE_SIZE,
    num_particles: int = 128,
    entropy_particles: int = 1024,
    include_self: bool = True,
    seed: int = 0,
    chunk_rows: int = 4096,
    executor: str = "local",
    executor_options: dict[str, Any] | None = None,
    progress: bool = False,
) -> TensorDict:
    """Eq. 5 for fitted occupancy mixtures, by Monte Carlo integration (App. B.2, B.3).

    For each policy ``i``, particles ``s_j ~ d_i`` give (App. B.2)

    * ``H_i = -mean_j log d_i(s_j)`` over ``entropy_particles`` particles,
    * ``KL_i = mean_j [log d_i(s_j) - log d_Psi(s_j)]`` over ``num_particles``
      other particles,
    * ``rho_i = H_i + KL_i`` (eq. 5),

    where ``d_Psi`` is the uniform mixture of the reference policies' mixtures
    (App. B.3: with a reference of ``R`` policies that includes ``i``,
    ``KL_i <= log R``, Prop. 1, so a small reference keeps the KL term from
    saturating). With ``include_self``, a policy outside the reference is scored
    against the reference plus itself (``R + 1`` policies, ``KL_i <= log(R + 1)``):
    without it, a degenerate policy far from every reference policy (one that
    falls at once) would get an unbounded KL and a top score.

    **Estimator form.** ``rho`` is estimated in the sum form ``H + KL``, not in
    the cross-entropy form ``-mean_j log d_Psi(s_j)``, because the sum form has
    the lower variance at the same cost. ``Var[log d_Psi(s)]`` is about
    ``Var[log d_i(s)]`` (``d / 2`` for a Gaussian), the variance of the entropy
    term, while the paired log-ratio of ``KL`` varies little (it is exactly
    ``log R`` for a policy far from all others and ``0`` for one identical to all
    of them); and the costly part, ``log d_Psi`` (``R * K`` components per
    particle), enters only the ``KL`` term, so ``KL`` gets few particles and
    ``H``, which only evaluates the policy's own ``K`` components, many cheap
    ones. ``test_curation.py`` checks the variance against the cross-entropy
    form. Component counts are stratified
    (:func:`~torchrl_opc.curation.gmm_sample`), which lowers the variance
    further, and the bound ``KL_i <= log R`` holds exactly for the estimate.

    Args:
        gmms: ``M`` fitted mixtures (:func:`~torchrl_opc.curation.fit_gmms`).
        reference: the policies of ``d_Psi``: a number ``R`` (a uniform random
            subset of that size, drawn with ``seed``; the whole population if
            ``R >= M``), a 1-D tensor of policy indices, or ``None`` (all ``M``,
            when ``mean(rho)`` estimates ``H(d_Psi)``, App. B.1).
        num_particles: Monte Carlo particles per policy for ``KL`` (each is
            evaluated under all ``R * K`` reference components).
        entropy_particles: Monte Carlo particles per policy for ``H`` (each is
            evaluated under the policy's own ``K`` components only).
        include_self: score a policy outside the reference against the
            reference plus itself (see above); ``False`` scores it against the
            reference alone.
        seed: seed of the reference subset and of the particles.
        chunk_rows: particles evaluated at once against the reference, at most
            (fewer when ``R * K`` is large: the buffer stays under ~64 MiB).
        executor: ``"local"``, or ``"ray"``: ``d_Psi`` is broadcast and blocks
            of policies are scored as Ray tasks (the same numbers: each policy's
            particles are keyed by its index).
        executor_options: the Ray options (see :func:`occupancy_uniqueness`).
        progress: count the policies scored (a tqdm bar on a terminal, else a
            plain line every 30 s).

    Returns:
        A TensorDict ``[M]`` (indexed like the population) of float64
        ``"entropy"``, ``"kl"``, ``"score"`` and boolean ``"in_reference"``.

    Examples:
        >>> import torch
        >>> from torchrl_opc.curation import fit_gmms, uniqueness_from_gmms
        >>> gen = torch.Generator().manual_seed(0)
        >>> centers = torch.tensor([0.0, 0.0, 0.0, 50.0]).view(4, 1, 1)
        >>> gmms = fit_gmms(torch.randn(4, 500, 1, generator=gen) + centers, num_components=1)
        >>> out = uniqueness_from_gmms(gmms, reference=None, num_particles=1000)
        >>> out["kl"].round(decimals=1).tolist()  # log 4/3 for the three alike, log 4 alone
        [0.3, 0.3, 0.3, 1.4]
        >>> bool(torch.allclose(out["entropy"] + out["kl"], out["score"]))
        True
    """
    covariance_type = _check_gmms(gmms)
    check_positive_int("num_particles", num_particles)
    check_positive_int("entropy_particles", entropy_particles)
    check_positive_int("chunk_rows", chunk_rows)
    seed = check_seed("seed", seed)
    check_bool("include_self", include_self)
    num = gmms.batch_size[0]
    ref = _reference_indices(reference, num, torch.Generator().manual_seed(derive_seed(seed, 0)))
    position = torch.full((num,), -1, dtype=torch.long)
    position[ref] = torch.arange(len(ref))
    mixture = _reference_mixture(gmms[ref], covariance_type == "full")
    terms = {
        "num_particles": num_particles,
        "entropy_particles": entropy_particles,
        "include_self": include_self,
        "seed": seed,
        "chunk_rows": chunk_rows,
    }
    if executor == "ray":
        # d_Psi goes with every task; each task scores a block of policies
        blocks = [(a, min(a + RAY_SCORE_BLOCK, num)) for a in range(0, num, RAY_SCORE_BLOCK)]
        arguments = ((mixture, gmms[a:b].to_dict(), a, position[a:b], terms) for a, b in blocks)
        parts = run_in_order(_score_task, arguments, check_ray_options(executor_options))
        with progress_bar("scoring", num, unit="policies", enabled=progress) as bar:
            parts = list(_counted(parts, bar, [b - a for a, b in blocks]))
        entropy, kl = (torch.cat(part) for part in zip(*parts, strict=True))
    elif executor == "local":
        if executor_options:
            raise ValueError("executor_options are options of executor='ray'.")
        with progress_bar("scoring", num, unit="policies", enabled=progress) as bar:
            entropy, kl = _score_policies(mixture, gmms, 0, position, **terms, bar=bar)
    else:
        raise ValueError(f"executor must be 'local' or 'ray', got {executor!r}.")
    return TensorDict(
        {"entropy": entropy, "kl": kl, "score": entropy + kl, "in_reference": position >= 0},
        batch_size=[num],
    )


def _reference_mixture(reference: TensorDictBase, full: bool) -> dict[str, Any]:
    """``d_Psi``'s log density as one matrix product with the particles' quadratic features.

    Centered on the reference's mean, which keeps float64 cancellation negligible.
    """
    weights, means, prec = (reference[key] for key in ("weights", "means", "precisions_cholesky"))
    center = (weights.unsqueeze(-1) * means).sum(1).mean(0)
    coef = _log_density_coefficients(weights, means - center, prec)  # [R, F, K]
    num_ref, k = coef.shape[0], coef.shape[-1]
    coef = coef.permute(1, 0, 2).reshape(coef.shape[1], num_ref * k)
    return {"center": center, "coef": coef, "num_ref": num_ref, "k": k, "full": full}


def _score_policies(
    mixture: dict[str, Any],
    gmms: TensorDictBase,
    first_policy: int,
    position: torch.Tensor,
    *,
    num_particles: int,
    entropy_particles: int,
    include_self: bool,
    seed: int,
    chunk_rows: int,
    bar: Any = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(H_i, KL_i)`` of the policies ``first_policy, ...`` whose mixtures are ``gmms``.

    ``position[i]`` is policy ``i``'s place in the reference (``-1``: outside);
    ``bar`` (a progress bar, or ``None``) counts the policies scored.
    Each policy's particles come from its own generator, keyed by its index:
    how the population is split changes no number.
    """
    center, coef, num_ref, k = (mixture[key] for key in ("center", "coef", "num_ref", "k"))
    num = gmms.batch_size[0]
    own_count = torch.where(position >= 0, num_ref, num_ref + 1 if include_self else num_ref)
    entropy = torch.empty(num, dtype=torch.float64)
    kl = torch.empty(num, dtype=torch.float64)
    # at most chunk_rows particles and ~64 MiB of reference log densities at once
    rows = min(chunk_rows, 2**23 // (num_ref * k))
    per_chunk = max(1, rows // num_particles)
    buffer = torch.empty(min(per_chunk, num) * num_particles, num_ref * k, dtype=torch.float64)
    for start in range(0, num, per_chunk):
        idx = torch.arange(start, min(start + per_chunk, num))
        gens = [
            torch.Generator().manual_seed(derive_seed(seed, 1, first_policy + i))
            for i in idx.tolist()
        ]
        sub = gmms[idx]
        cheap = gmm_sample(sub, entropy_particles, generator=gens)  # only d_i is evaluated here
        entropy[idx] = -gmm_log_prob(sub, cheap).mean(-1)
        particles = gmm_sample(sub, num_particles, generator=gens)  # [B, N, d]
        log_own = gmm_log_prob(sub, particles)  # [B, N]
        phi = _quadratic_features(particles - center, mixture["full"]).flatten(0, 1)
        log_ref = torch.mm(phi, coef, out=buffer[: len(phi)])  # one buffer for all chunks
        log_ref = log_ref.view(len(idx), num_particles, num_ref * k)  # [B, N, R * K]
        # a reference policy's own components are left out here and enter as log_own below
        # (one evaluation of d_i for both terms: the estimate obeys KL <= log R exactly)
        members = (position[idx] >= 0).nonzero().squeeze(-1)
        own_cols = position[idx][members].unsqueeze(-1) * k + torch.arange(k)  # [b, K]
        log_ref[members.unsqueeze(-1), :, own_cols] = -math.inf
        log_others = _logsumexp_(log_ref)
        with_self = (position[idx] >= 0) | include_self
        log_sum = torch.where(
            with_self.unsqueeze(-1), torch.logaddexp(log_own, log_others), log_others
        )
        log_mix = log_sum - own_count[idx].to(torch.float64).log().unsqueeze(-1)
        kl[idx] = (log_own - log_mix).mean(-1)
        if bar is not None:
            bar.update(len(idx))
    return entropy, kl


def _counted(parts: Iterable[Any], bar: Any, sizes: list[int]) -> Iterator[Any]:
    """``parts`` as they come, ``bar`` counting ``sizes[i]`` at the ``i``-th."""
    for part, size in zip(parts, sizes, strict=True):
        bar.update(size)
        yield part


def _score_task(
    mixture: dict[str, Any],
    gmms: dict[str, Any],
    first_policy: int,
    position: torch.Tensor,
    terms: dict[str, Any],
    num_cpus: float = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A Ray task: :func:`_score_policies` of one block of policies."""
    torch.set_num_threads(max(1, int(num_cpus)))
    gmms = TensorDict.from_dict(gmms, batch_dims=1)
    return _score_policies(mixture, gmms, first_policy, position, **terms)


def _fit_padded(
    trajectories: TensorDictBase, keys: tuple, fit: dict[str, Any], first_policy: int
) -> TensorDict:
    """The mixtures of padded trajectories ``[M, n, T]`` (policies ``first_policy, ...``)."""
    observation_key, mask_key, stride = keys
    for name, key in (("observation_key", observation_key), ("mask_key", mask_key)):
        if key not in trajectories.keys(include_nested=True):
            raise ValueError(f"trajectories has no entry {key!r} ({name}).")
    obs, mask = trajectories.get(observation_key), trajectories.get(mask_key)
    if obs.ndim != 4 or mask.shape != obs.shape[:3]:
        raise ValueError(
            f"trajectories[{observation_key!r}] must be [M, n, T, d] and "
            f"trajectories[{mask_key!r}] [M, n, T], got {list(obs.shape)} and {list(mask.shape)}."
        )
    return fit_gmms(obs[:, :, ::stride], mask[:, :, ::stride], first_policy=first_policy, **fit)


def _fit_store_chunk(
    path: str, policies: tuple[int, int], keys: tuple, fit: dict[str, Any], num_cpus: float = 1
) -> dict[str, Any]:
    """The mixtures of the policies ``[start, stop)`` of the store in ``path`` (a Ray task)."""
    torch.set_num_threads(max(1, int(num_cpus)))
    store = TrajectoryStore.load(path)
    padded = store.trajectories([keys[0]], policies=slice(*policies))
    return _fit_padded(padded, keys, fit, first_policy=policies[0]).to_dict()


def _fit_store_chunks(
    store: TrajectoryStore,
    keys: tuple,
    fit: dict[str, Any],
    executor: str,
    executor_options: dict[str, Any] | None,
    bar: Any,
) -> TensorDict:
    """The mixtures of every policy of ``store``, fitted chunk by chunk (``bar`` counts them).

    Only one chunk's trajectories are padded at a time; with
    ``executor="ray"`` each chunk is a Ray task that reads the store from its
    path (a filesystem every worker sees) and returns its mixtures only.
    """
    per_chunk, num = store.meta["policies_per_chunk"], store.meta["num_policies"]
    chunks = [(start, min(start + per_chunk, num)) for start in range(0, num, per_chunk)]
    if executor == "ray":
        arguments = ((str(store.path), chunk, keys, fit) for chunk in chunks)
        tasks = run_in_order(_fit_store_chunk, arguments, check_ray_options(executor_options))
        fitted = (TensorDict.from_dict(part, batch_dims=1) for part in tasks)
    else:
        if executor_options:
            raise ValueError("executor_options are options of executor='ray'.")
        fitted = (
            _fit_padded(store.trajectories([keys[0]], policies=slice(*c)), keys, fit, c[0])
            for c in chunks
        )
    return torch.cat(list(_counted(fitted, bar, [b - a for a, b in chunks])))


def occupancy_uniqueness(
    trajectories: TensorDictBase | TrajectoryStore,
    *,
    num_components: int = 3,
    covariance_type: CovarianceType = "full",
    backend: Backend = "torch",
    reference: int | torch.Tensor | None = DEFAULT_REFERENCE_SIZE,
    num_particles: int = 128,
    entropy_particles: int = 1024,
    include_self: bool = True,
    stride: int = 1,
    reg_covar: float = 1e-6,
    max_iter: int = 100,
    tol: float = 1e-3,
    seed: int = 0,
    n_jobs: int = 1,
    observation_key: str | tuple[str, ...] = "observation",
    mask_key: str | tuple[str, ...] = ("collector", "mask"),
    executor: str = "local",
    executor_options: dict[str, Any] | None = None,
    progress: bool = False,
) -> TensorDict:
    """The OPC score ``rho = H(d_i) + KL(d_i || d_Psi)`` of every policy (eq. 5, App. B).

    One Gaussian mixture per policy is fitted to its temporally downsampled
    valid states (App. B.2, :func:`~torchrl_opc.curation.fit_gmms`), and the
    score is estimated from them by :func:`uniqueness_from_gmms` (Monte Carlo in
    the sum form ``H + KL``, the lower-variance one; reference subset of App.
    B.3). Degenerate policies (a few states, all states identical) get finite
    scores. Every random draw is keyed by the policy's index, so the scores do
    not depend on how the work is split: a
    :class:`~torchrl_opc.data.TrajectoryStore` is fitted chunk by chunk (one
    chunk padded in memory at a time), here or as Ray tasks
    (``executor="ray"``), with the same scores as its padded trajectories.

    Args:
        trajectories: batch ``[M, n, T]`` (``M`` policies, ``n`` trajectories
            each, ``T`` padded steps) with float ``observation_key``
            ``[M, n, T, d]`` and boolean ``mask_key`` ``[M, n, T]`` (valid steps);
            or a complete :class:`~torchrl_opc.data.TrajectoryStore`.
        num_components: Gaussian components per policy.
        covariance_type: ``"full"`` or ``"diag"``.
        backend: ``"torch"`` (batched EM, fast) or ``"sklearn"`` (reference).
        reference: policies of ``d_Psi``: a subset size (seeded uniform
            subset), a 1-D tensor of indices, or ``None`` for the whole population.
        num_particles: Monte Carlo particles per policy for the KL term.
        entropy_particles: Monte Carlo particles per policy for the entropy.
        include_self: score policies outside the reference against the
            reference plus themselves (:func:`uniqueness_from_gmms`).
        stride: keep every ``stride``-th step of each trajectory (``t = 0,
            stride, ...``) on top of the collector's own ``downsample``.
        reg_covar: added to every covariance diagonal.
        max_iter: EM iterations at most.
        tol: EM convergence threshold on the mean log-likelihood.
        seed: seed of the EM initializations, the reference subset and the particles.
        n_jobs: worker processes of the sklearn backend.
        observation_key: key of the states.
        mask_key: key of the valid-step mask.
        executor: where a store's chunks are fitted: ``"local"`` or ``"ray"``
            (stateless tasks that read the store from its path and return
            mixtures only; the reference and the scores are computed here).
        executor_options: the Ray options, as the population collector's
            ``backend_options`` (``ray_init_config``, ``remote_config``,
            ``max_inflight``, ``max_retries``).
        progress: count the policies fitted, then those scored (a tqdm bar on a
            terminal, else a plain line every 30 s).

    Returns:
        A TensorDict ``[M]`` of float64 ``"entropy"``, ``"kl"``, ``"score"``,
        boolean ``"in_reference"``, and the fitted mixtures under ``"gmm"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.curation import occupancy_uniqueness, select_top
        >>> gen = torch.Generator().manual_seed(0)
        >>> obs = torch.randn(6, 2, 30, 3, generator=gen).cumsum(2)  # random walks
        >>> mask = torch.ones(6, 2, 30, dtype=torch.bool)
        >>> mask[0, :, 3:] = False  # policy 0 falls after 3 steps
        >>> td = TensorDict({"observation": obs, ("collector", "mask"): mask}, [6, 2, 30])
        >>> scores = occupancy_uniqueness(td, reference=4, num_particles=64)
        >>> scores.batch_size, bool(scores["score"].isfinite().all())
        (torch.Size([6]), True)
        >>> 0 in select_top(scores["score"], 0.5).tolist()
        False
    """
    check_positive_int("stride", stride)
    fit = {
        "num_components": num_components,
        "covariance_type": covariance_type,
        "backend": backend,
        "reg_covar": reg_covar,
        "max_iter": max_iter,
        "tol": tol,
        "seed": seed,
        "n_jobs": n_jobs,
    }
    keys = (observation_key, mask_key, stride)
    if isinstance(trajectories, TrajectoryStore):
        if executor not in ("local", "ray"):
            raise ValueError(f"executor must be 'local' or 'ray', got {executor!r}.")
        num = trajectories.meta["num_policies"]
        with progress_bar("fitting GMMs", num, unit="policies", enabled=progress) as bar:
            gmms = _fit_store_chunks(trajectories, keys, fit, executor, executor_options, bar)
    elif isinstance(trajectories, TensorDictBase):
        if executor != "local":
            raise ValueError(
                f"executor={executor!r} fits the chunks of a TrajectoryStore; pass the store."
            )
        gmms = _fit_padded(trajectories, keys, fit, first_policy=0)
    else:
        raise TypeError(
            "trajectories must be a TensorDict or a TrajectoryStore, got "
            f"{type(trajectories).__name__}."
        )
    scores = uniqueness_from_gmms(
        gmms,
        reference=reference,
        num_particles=num_particles,
        entropy_particles=entropy_particles,
        include_self=include_self,
        seed=seed,
        executor=executor,
        executor_options=executor_options,
        progress=progress,
    )
    scores.set("gmm", gmms)
    return scores
