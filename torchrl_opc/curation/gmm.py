"""One Gaussian mixture per policy: fitting, densities and sampling (App. B.2).

A batch of ``M`` mixtures of ``K`` components in ``d`` dims is a
:class:`~tensordict.TensorDict` with batch size ``[M]`` and float64 entries in
scikit-learn's parameterisation:

* ``"weights"`` ``[M, K]``: mixing weights (rows sum to one);
* ``"means"`` ``[M, K, d]``;
* ``"precisions_cholesky"``: ``[M, K, d, d]`` upper-triangular factors ``P``
  with precision ``P @ P.T`` (``covariance_type="full"``), or ``[M, K, d]``
  inverse standard deviations (``"diag"``), exactly as
  ``sklearn.mixture.GaussianMixture.precisions_cholesky_``.

Two backends fit them. ``"sklearn"`` runs scikit-learn's ``GaussianMixture``
(the reference) policy after policy. ``"torch"`` runs the same EM on
thousands of mixtures at once: k-means initialization (k-means++ seeding and
10 Lloyd steps, where scikit-learn runs ``KMeans`` to convergence),
``reg_covar`` on the covariance diagonals, the same stopping rule (the mean
log-likelihood changes by less than ``tol``), and each E- and M-step one batched
matrix product with the points' quadratic features. It runs in float64: a
float32 full-covariance EM breaks in Cholesky on near-degenerate Hopper states.
On well-separated data both reach the same optimum (log-likelihood per point
within 1e-3, ``test_curation.py``); elsewhere EM's local optima differ per
policy, equally good on average.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_opc._checks import check_positive_int, check_seed
from torchrl_opc._seeding import derive_seed

__all__ = ["fit_gmms", "gmm_log_prob", "gmm_sample"]

Backend = Literal["torch", "sklearn"]
CovarianceType = Literal["full", "diag"]

# Pseudo-count pulling a component towards the whole data set: a component that
# lost all its points gets the data's mean and covariance (with a negligible
# weight) instead of a spike at the origin; others move by ~1e-10 relative.
_EMPTY_PRIOR = 1e-10
# Largest ridge tried when a covariance is not positive definite (x10 each try).
_MAX_RIDGE_TRIES = 8
_LLOYD_ITERATIONS = 10


def _check_states(states: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Validate ``states [M, ..., d]`` and return the boolean ``mask [M, ...]``."""
    if not isinstance(states, torch.Tensor):
        raise TypeError(f"states must be a torch.Tensor, got {type(states).__name__}.")
    if states.ndim < 3 or not states.is_floating_point():
        raise ValueError(
            f"states must be a floating tensor [M, ..., d] with at least 3 dims, "
            f"got {states.dtype} {list(states.shape)}."
        )
    if mask is None:
        mask = torch.ones(states.shape[:-1], dtype=torch.bool)
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"mask must be a torch.Tensor, got {type(mask).__name__}.")
    if mask.dtype != torch.bool or mask.shape != states.shape[:-1]:
        raise ValueError(
            f"mask must be a boolean tensor of shape {list(states.shape[:-1])}, "
            f"got {mask.dtype} {list(mask.shape)}."
        )
    counts = mask.flatten(1).sum(1)
    if (counts == 0).any():
        empty = (counts == 0).nonzero().flatten()[:5].tolist()
        raise ValueError(f"mask has no valid state for policies {empty} (first 5 shown).")
    return mask


def _check_gmms(gmms: TensorDictBase) -> str:
    """Validate a batch of mixtures and return its covariance type."""
    if not isinstance(gmms, TensorDictBase):
        raise TypeError(f"gmms must be a TensorDict, got {type(gmms).__name__}.")
    missing = {"weights", "means", "precisions_cholesky"} - set(gmms.keys())
    if missing:
        raise ValueError(f"gmms lacks the entries {sorted(missing)}.")
    if gmms.batch_dims != 1:
        raise ValueError(f"gmms must have one batch dim [M], got {list(gmms.batch_size)}.")
    means, prec = gmms["means"], gmms["precisions_cholesky"]
    if means.ndim != 3 or gmms["weights"].shape != means.shape[:2]:
        raise ValueError(
            f"gmms must hold weights [M, K] and means [M, K, d], got "
            f"{list(gmms['weights'].shape)} and {list(means.shape)}."
        )
    if prec.shape == means.shape:
        return "diag"
    if prec.shape == (*means.shape, means.shape[-1]):
        return "full"
    raise ValueError(
        f"gmms['precisions_cholesky'] must be [M, K, d, d] or [M, K, d], got {list(prec.shape)}."
    )


def _component_log_prob(x: torch.Tensor, means, prec, log_weights) -> torch.Tensor:
    """``log w_k + log N(x | mu_k, Sigma_k)``: ``x [B, N, d]`` -> ``[B, K, N]``."""
    d = x.shape[-1]
    if prec.ndim == 4:  # full: y = (x - mu) @ P, as scikit-learn
        y = torch.matmul(x.unsqueeze(1), prec) - torch.matmul(means.unsqueeze(2), prec)
        log_det = prec.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    else:
        y = (x.unsqueeze(1) - means.unsqueeze(2)) * prec.unsqueeze(2)
        log_det = prec.log().sum(-1)
    maha = y.square().sum(-1)
    return (log_weights + log_det - 0.5 * d * math.log(2 * math.pi)).unsqueeze(-1) - 0.5 * maha


def gmm_log_prob(gmms: TensorDictBase, x: torch.Tensor) -> torch.Tensor:
    """Log density of mixture ``i`` at its own points ``x[i]``.

    Args:
        gmms: ``M`` mixtures (see the module docstring).
        x: ``[M, N, d]`` points, row ``i`` evaluated under mixture ``i``.

    Returns:
        ``[M, N]`` float64 log densities.

    Examples:
        >>> import torch
        >>> from torchrl_opc.curation import fit_gmms, gmm_log_prob
        >>> states = torch.randn(2, 100, 3, generator=torch.Generator().manual_seed(0))
        >>> gmms = fit_gmms(states, num_components=1)
        >>> gmm_log_prob(gmms, states).shape
        torch.Size([2, 100])
    """
    _check_gmms(gmms)
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"x must be a torch.Tensor, got {type(x).__name__}.")
    means = gmms["means"]
    if x.ndim != 3 or x.shape[0] != means.shape[0] or x.shape[-1] != means.shape[-1]:
        raise ValueError(
            f"x must have shape [{means.shape[0]}, N, {means.shape[-1]}], got {list(x.shape)}."
        )
    joint = _component_log_prob(
        x.to(means.dtype), means, gmms["precisions_cholesky"], gmms["weights"].log()
    )
    return joint.logsumexp(1)


def _covariance_cholesky(prec: torch.Tensor) -> torch.Tensor:
    """Lower factor ``A`` of the covariance ``A @ A.T`` from ``P`` (precision ``P @ P.T``)."""
    eye = torch.eye(prec.shape[-1], dtype=prec.dtype).expand_as(prec)
    return torch.linalg.solve_triangular(prec, eye, upper=True).mT


def gmm_sample(
    gmms: TensorDictBase,
    num_samples: int,
    *,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
) -> torch.Tensor:
    """Draw ``num_samples`` particles from each mixture (the particles of App. B.2).

    Component counts are stratified (systematic sampling over the cumulative
    weights: component ``k`` gets ``floor`` or ``ceil`` of ``num_samples * w_k``
    particles), which keeps every Monte Carlo average unbiased and removes the
    variance of multinomial component counts.

    Args:
        gmms: ``M`` mixtures (see the module docstring).
        num_samples: particles per mixture.
        generator: random generator (same state, same particles), or one per
            mixture: mixture ``i`` then draws from ``generator[i]`` only, so its
            particles do not depend on which mixtures are sampled with it.

    Returns:
        ``[M, num_samples, d]`` float64 particles.

    Examples:
        >>> import torch
        >>> from torchrl_opc.curation import fit_gmms, gmm_sample
        >>> gen = torch.Generator().manual_seed(0)
        >>> gmms = fit_gmms(torch.randn(4, 50, 2, generator=gen))
        >>> gmm_sample(gmms, 10, generator=gen).shape
        torch.Size([4, 10, 2])
    """
    _check_gmms(gmms)
    check_positive_int("num_samples", num_samples)
    weights, means, prec = gmms["weights"], gmms["means"], gmms["precisions_cholesky"]
    num, k, d = means.shape
    if isinstance(generator, Sequence):
        if len(generator) != num:
            raise ValueError(
                f"generator must be one generator or one per mixture ({num}), got {len(generator)}."
            )
        offset = torch.stack([torch.rand(1, generator=g, dtype=weights.dtype) for g in generator])
        z = torch.stack([torch.randn(num_samples, d, generator=g) for g in generator])
    else:
        offset = torch.rand(num, 1, generator=generator, dtype=weights.dtype)
        # float32 draws (5x faster than float64 ones; no Monte Carlo average can tell)
        z = torch.randn(num, num_samples, d, generator=generator)
    z = z.to(weights.dtype)
    u = (torch.arange(num_samples, dtype=weights.dtype) + offset) / num_samples
    comp = torch.searchsorted(weights.cumsum(-1).contiguous(), u).clamp_(max=k - 1)
    mu = means.gather(1, comp.unsqueeze(-1).expand(-1, -1, d))
    if prec.ndim == 4:  # every component's transform of every draw, then pick: all bmm
        spread = z.unsqueeze(1) @ _covariance_cholesky(prec).mT  # [M, K, N, d]
        return mu + spread.gather(1, comp[:, None, :, None].expand(-1, 1, -1, d)).squeeze(1)
    return mu + z / prec.gather(1, comp.unsqueeze(-1).expand(-1, -1, d))


# ------------------------------------------------------- densities as one matrix product


def _quadratic_features(x: torch.Tensor, full: bool) -> torch.Tensor:
    """``[1, x, x_i x_j (i <= j)]`` (full) or ``[1, x, x^2]`` (diag) of ``x [..., d]``.

    A Gaussian log density is linear in these features (coefficients from
    :func:`_log_density_coefficients`), so the log densities of many components
    at many points are one matrix product, and their sufficient statistics too.
    """
    if full:  # row by row, in torch.triu_indices order (3x faster than gathering)
        quad = [x[..., r : r + 1] * x[..., r:] for r in range(x.shape[-1])]
    else:
        quad = [x.square()]
    return torch.cat([torch.ones_like(x[..., :1]), x, *quad], -1)


def _log_density_coefficients(weights, means, prec) -> torch.Tensor:
    """Coefficients ``[..., F, K]``: ``_quadratic_features(x) @ C = log w_k + log N(x | k)``."""
    d = means.shape[-1]
    if prec.ndim == means.ndim + 1:  # full: precision P P^T
        precision = prec @ prec.mT  # [..., K, d, d]
        i, j = torch.triu_indices(d, d)
        quad = -0.5 * precision[..., i, j] * torch.where(i == j, 1.0, 2.0).to(prec.dtype)
        lin = (precision @ means.unsqueeze(-1)).squeeze(-1)
        log_det = prec.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    else:
        precision = prec.square()
        quad = -0.5 * precision
        lin = precision * means
        log_det = prec.log().sum(-1)
    const = weights.log() + log_det - 0.5 * d * math.log(2 * math.pi) - 0.5 * (lin * means).sum(-1)
    return torch.cat([const.unsqueeze(-1), lin, quad], -1).mT


# --------------------------------------------------------------------------- torch EM


def _per_row_multinomial(
    weights: torch.Tensor, counts: list[int], generators: list[torch.Generator]
) -> torch.Tensor:
    """One index per row of ``weights [B, L]``, row ``i`` drawn from ``generators[i]``.

    Row ``i``'s draw reads its ``counts[i]`` leading (valid) entries only: how
    far the batch pads it changes nothing.
    """
    return torch.cat(
        [
            torch.multinomial(row[:count], 1, generator=gen)
            for row, count, gen in zip(weights, counts, generators, strict=True)
        ]
    )


def _kmeans_responsibilities(
    x: torch.Tensor, w: torch.Tensor, k: int, generators: list[torch.Generator]
) -> torch.Tensor:
    """Hard k-means (k-means++ seeding, Lloyd steps) assignments ``[B, L, K]`` of valid points.

    Row ``i``'s seeding draws from ``generators[i]`` only.
    """
    batch = torch.arange(x.shape[0])
    counts = w.sum(-1).to(torch.int64).tolist()  # valid points lead each row
    first = _per_row_multinomial(w, counts, generators)
    centers = [x[batch, first]]
    dist = (x - centers[0].unsqueeze(1)).square().sum(-1)
    for _ in range(1, k):
        # D^2 sampling over valid points; all-identical points fall back to uniform
        pick = _per_row_multinomial(w * dist + w * 1e-300, counts, generators)
        centers.append(x[batch, pick])
        dist = torch.minimum(dist, (x - centers[-1].unsqueeze(1)).square().sum(-1))
    centers = torch.stack(centers, 1)  # [B, K, d]
    eye = torch.eye(k, dtype=x.dtype)
    for step in range(_LLOYD_ITERATIONS + 1):
        # argmin_k |x - c_k|^2 = argmin_k |c_k|^2 - 2 x.c_k
        labels = (centers.square().sum(-1).unsqueeze(1) - 2 * x @ centers.mT).argmin(-1)
        onehot = eye[labels] * w.unsqueeze(-1)  # [B, L, K]
        if step == _LLOYD_ITERATIONS:
            return onehot
        counts = onehot.sum(1).unsqueeze(-1)
        moved = (onehot.mT @ x) / counts.clamp_min(1)
        centers = torch.where(counts > 0, moved, centers)  # empty clusters stay put
    raise AssertionError  # unreachable


def _m_step(
    stats: torch.Tensor, total: torch.Tensor, d: int, reg_covar: float, full: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Parameters from the weighted feature sums ``stats [B, K, F]`` of each component.

    ``total [B, F]`` (the sums over all points) enter with weight ``_EMPTY_PRIOR``:
    a component that lost its points becomes the whole data's Gaussian, with a
    negligible weight, rather than a spike at the origin (scikit-learn's fate).
    """
    stats = stats + _EMPTY_PRIOR * total.unsqueeze(1)
    nk = stats[..., 0]
    means = stats[..., 1 : 1 + d] / nk.unsqueeze(-1)
    second = stats[..., 1 + d :] / nk.unsqueeze(-1)
    if full:
        i, j = torch.triu_indices(d, d)
        moment = torch.zeros(*nk.shape, d, d, dtype=stats.dtype)
        moment[..., i, j] = second
        moment[..., j, i] = second
        cov = moment - means.unsqueeze(-1) * means.unsqueeze(-2)
        prec = _precision_cholesky(cov, reg_covar)
    else:
        prec = (second - means.square()).clamp_min(0).add(reg_covar).rsqrt()
    return nk / nk.sum(-1, keepdim=True), means, prec


def _precision_cholesky(cov: torch.Tensor, reg_covar: float) -> torch.Tensor:
    """``P`` (upper) with ``P @ P.T = (cov + ridge I)^-1``; the ridge grows where Cholesky fails."""
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype)
    ridge = torch.full(cov.shape[:-2], reg_covar, dtype=cov.dtype)
    for _ in range(_MAX_RIDGE_TRIES):
        chol, info = torch.linalg.cholesky_ex(cov + ridge[..., None, None] * eye)
        failed = info > 0
        if not failed.any():
            break
        ridge = torch.where(failed, ridge * 10, ridge)
    else:  # pathological scale: fall back to the diagonal of the covariance
        diag = cov.diagonal(dim1=-2, dim2=-1).clamp_min(0) + ridge.unsqueeze(-1)
        chol = torch.where(failed[..., None, None], torch.diag_embed(diag.sqrt()), chol)
    return torch.linalg.solve_triangular(chol, eye.expand_as(chol), upper=False).mT


def _em_batch(
    x: torch.Tensor,
    w: torch.Tensor,
    k: int,
    full: bool,
    reg_covar: float,
    max_iter: int,
    tol: float,
    generators: list[torch.Generator],
) -> dict[str, torch.Tensor]:
    """EM on ``B`` padded point sets ``x [B, L, d]`` with 0/1 weights ``w [B, L]``.

    Set ``i``'s initialization draws from ``generators[i]`` only.

    The points are centered per set (the means are shifted back at the end), so
    the moment form of the covariance loses nothing to cancellation in float64.
    """
    d = x.shape[-1]
    n = w.sum(-1)
    center = (w.unsqueeze(-1) * x).sum(1) / n.unsqueeze(-1)
    x = (x - center.unsqueeze(1)) * w.unsqueeze(-1)
    phi = _quadratic_features(x, full) * w.unsqueeze(-1)  # [B, L, F], padding rows zero
    total = phi.sum(1)
    resp = _kmeans_responsibilities(x, w, k, generators)
    params = _m_step(resp.mT @ phi, total, d, reg_covar, full)
    out = [p.clone() for p in params]
    active = torch.arange(x.shape[0])
    finished = torch.zeros(x.shape[0], dtype=torch.bool)
    lower = torch.full((x.shape[0],), -math.inf, dtype=x.dtype)
    for _ in range(max_iter):
        joint = phi @ _log_density_coefficients(*params)  # [b, L, K]
        norm = joint.logsumexp(-1, keepdim=True)
        # padding rows have zero features: they add nothing. Clamping at e^-60 changes
        # nothing measurable and avoids exp's slow path on very negative inputs
        resp = (joint - norm).clamp_(min=-60.0).exp_()
        new_lower = (norm.squeeze(-1) * w).sum(-1) / n
        params = _m_step(resp.mT @ phi, total, d, reg_covar, full)
        done = ((new_lower - lower).abs() < tol) & ~finished
        lower = new_lower
        if done.any():
            for dst, src in zip(out, params, strict=True):
                dst[active[done]] = src[done]
            finished |= done
            if finished.all():
                break
            if 4 * finished.sum() >= len(active):  # drop the converged sets now and then
                keep = ~finished
                active, finished, lower, n, w, phi, total = (
                    t[keep] for t in (active, finished, lower, n, w, phi, total)
                )
                params = tuple(p[keep] for p in params)
    else:  # not converged within max_iter: keep the last M-step, as scikit-learn does
        for dst, src in zip(out, params, strict=True):
            dst[active[~finished]] = src[~finished]
    weights, means, prec = out
    return {"weights": weights, "means": means + center.unsqueeze(1), "precisions_cholesky": prec}


def _pack(states: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Valid states of each row, left-aligned: ``[B, L, d]`` float64 and weights ``[B, L]``."""
    flat_mask = mask.flatten(1, -1)
    flat = states.flatten(1, -2)
    counts = flat_mask.sum(1)
    length = int(counts.max())
    rows, cols = flat_mask.nonzero(as_tuple=True)
    pos = torch.arange(len(rows)) - (counts.cumsum(0) - counts).repeat_interleave(counts)
    x = torch.zeros(len(counts), length, states.shape[-1], dtype=torch.float64)
    x[rows, pos] = flat[rows, cols].to(torch.float64)
    w = torch.zeros(len(counts), length, dtype=torch.float64)
    w[rows, pos] = 1.0
    return x, w


def _fit_torch(states, mask, k, full, reg_covar, max_iter, tol, seed, first_policy, chunk_points):
    num, d = states.shape[0], states.shape[-1]
    counts = mask.flatten(1).sum(1)
    # time steps after the last valid one of a policy are never read (Hopper pads to 1,000)
    time_mask = mask.flatten(1, -2) if mask.ndim > 2 else mask.unsqueeze(1)
    steps = torch.arange(1, time_mask.shape[-1] + 1)
    last = torch.where(time_mask, steps, 0).amax(-1).amax(-1)  # [M]
    order = torch.sort(counts, stable=True).indices
    out = {
        "weights": torch.empty(num, k, dtype=torch.float64),
        "means": torch.empty(num, k, d, dtype=torch.float64),
        "precisions_cholesky": torch.empty(
            (num, k, d, d) if full else (num, k, d), dtype=torch.float64
        ),
    }
    start, chunk = 0, 0
    sorted_counts = counts[order].tolist()
    while start < num:
        # chunk of policies with similar counts: padded points within the budget
        stop = start + 1
        while stop < num and (stop + 1 - start) * sorted_counts[stop] <= chunk_points:
            stop += 1
        idx = order[start:stop]
        horizon = int(last[idx].max())
        x, w = _pack(states[idx, ..., :horizon, :], mask[idx, ..., :horizon])
        generators = [
            torch.Generator().manual_seed(derive_seed(seed, first_policy + i)) for i in idx.tolist()
        ]
        fitted = _em_batch(x, w, k, full, reg_covar, max_iter, tol, generators)
        for key, value in fitted.items():
            out[key][idx] = value
        start, chunk = stop, chunk + 1
    return out


# --------------------------------------------------------------------------- sklearn


def _fit_sklearn_one(x: np.ndarray, k, full, reg_covar, max_iter, tol, seed):
    """One ``GaussianMixture`` fit, padded to ``k`` components; the ridge grows if needed."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    if len(x) == 1:  # scikit-learn needs two samples: the same one twice is the same fit
        x = np.repeat(x, 2, axis=0)
    k_fit = min(k, len(x))  # and at least K of them
    reg = reg_covar
    for _ in range(_MAX_RIDGE_TRIES):
        gm = GaussianMixture(
            k_fit,
            covariance_type="full" if full else "diag",
            reg_covar=reg,
            max_iter=max_iter,
            tol=tol,
            random_state=seed % 2**32,
        )
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                gm.fit(x)
            break
        except ValueError:  # ill-defined covariance: retry with a larger ridge
            reg *= 10
    else:
        raise RuntimeError(f"scikit-learn could not fit a mixture even with reg_covar={reg}.")
    # fewer points than components: split the first component into identical copies
    pad = k - k_fit
    weights = gm.weights_.copy()
    weights[0] /= pad + 1
    return (
        np.concatenate([weights, np.full(pad, weights[0])]),
        np.concatenate([gm.means_, np.repeat(gm.means_[:1], pad, 0)]),
        np.concatenate([gm.precisions_cholesky_, np.repeat(gm.precisions_cholesky_[:1], pad, 0)]),
    )


def _fit_sklearn_block(points, first, k, full, reg_covar, max_iter, tol, seed):
    """Policies ``first, first + 1, ...`` one after the other, on one thread each."""
    from threadpoolctl import threadpool_limits

    # one BLAS/OpenMP thread per fit: tiny k-means runs are several times slower with more
    with threadpool_limits(1):
        return [
            _fit_sklearn_one(x, k, full, reg_covar, max_iter, tol, derive_seed(seed, first + i))
            for i, x in enumerate(points)
        ]


def _fit_sklearn(states, mask, k, full, reg_covar, max_iter, tol, seed, first_policy, n_jobs):
    from joblib import Parallel, delayed

    points = [states[i][mask[i]].to(torch.float64).numpy() for i in range(states.shape[0])]
    size = math.ceil(len(points) / (4 * n_jobs))
    blocks = Parallel(n_jobs=n_jobs)(
        delayed(_fit_sklearn_block)(
            points[start : start + size],
            first_policy + start,
            k,
            full,
            reg_covar,
            max_iter,
            tol,
            seed,
        )
        for start in range(0, len(points), size)
    )
    fits = [fit for block in blocks for fit in block]
    return {
        key: torch.from_numpy(np.stack([fit[j] for fit in fits]))
        for j, key in enumerate(("weights", "means", "precisions_cholesky"))
    }


def fit_gmms(
    states: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    num_components: int = 3,
    covariance_type: CovarianceType = "full",
    backend: Backend = "torch",
    reg_covar: float = 1e-6,
    max_iter: int = 100,
    tol: float = 1e-3,
    seed: int = 0,
    first_policy: int = 0,
    chunk_points: int = 262_144,
    n_jobs: int = 1,
) -> TensorDict:
    """Fit one Gaussian mixture to the valid states of each policy (App. B.2).

    Policy ``i`` (row ``i``, policy ``first_policy + i`` of the population) is
    initialized from a seed of ``(seed, first_policy + i)`` alone, so a mixture
    does not depend on which policies are fitted with it: fitting a population
    in pieces (chunks, workers) gives its mixtures fitted whole.

    Degenerate inputs give valid mixtures: a policy with fewer states than
    components gets identical components (the same density as fewer of them);
    identical states get a ``reg_covar`` covariance; a covariance that is still
    not positive definite gets a ridge ten times larger until it is.

    Args:
        states: ``[M, ..., d]`` states of each policy (e.g. ``[M, n, T, d]``).
        mask: boolean ``[M, ...]`` of valid states (all valid if ``None``); every
            policy needs at least one.
        num_components: ``K``, components per mixture.
        covariance_type: ``"full"`` or ``"diag"``.
        backend: ``"torch"`` (batched EM, the fast path) or ``"sklearn"``
            (``sklearn.mixture.GaussianMixture`` per policy, the reference).
        reg_covar: added to the covariance diagonals (scikit-learn's default).
        max_iter: EM iterations at most.
        tol: convergence threshold on the change of the mean log-likelihood.
        seed: seed of the k-means initializations (same seed, same mixtures).
        first_policy: the population index of row 0 (keys the initializations).
        chunk_points: the torch backend fits as many mixtures at once as fit
            this many padded states (memory ~ ``chunk_points * K * d * 24`` bytes).
        n_jobs: worker processes of the sklearn backend (one thread each).

    Returns:
        A TensorDict ``[M]`` of float64 ``"weights"``, ``"means"`` and
        ``"precisions_cholesky"`` (module docstring).

    Examples:
        >>> import torch
        >>> from torchrl_opc.curation import fit_gmms
        >>> states = torch.randn(5, 2, 40, 3, generator=torch.Generator().manual_seed(0))
        >>> mask = torch.ones(5, 2, 40, dtype=torch.bool)
        >>> mask[0, :, 2:] = False  # policy 0: 4 states only
        >>> gmms = fit_gmms(states, mask, num_components=3)
        >>> gmms["means"].shape, gmms["precisions_cholesky"].shape
        (torch.Size([5, 3, 3]), torch.Size([5, 3, 3, 3]))
        >>> bool(torch.allclose(gmms["weights"].sum(-1), torch.ones(5, dtype=torch.float64)))
        True
    """
    mask = _check_states(states, mask)
    if not torch.isfinite(states[mask]).all():
        raise ValueError("states must be finite where mask is True.")
    check_positive_int("num_components", num_components)
    check_positive_int("max_iter", max_iter)
    check_positive_int("chunk_points", chunk_points)
    check_positive_int("n_jobs", n_jobs)
    seed = check_seed("seed", seed)
    check_seed("first_policy", first_policy)
    if covariance_type not in ("full", "diag"):
        raise ValueError(f"covariance_type must be 'full' or 'diag', got {covariance_type!r}.")
    if backend not in ("torch", "sklearn"):
        raise ValueError(f"backend must be 'torch' or 'sklearn', got {backend!r}.")
    for name, value in (("reg_covar", reg_covar), ("tol", tol)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise ValueError(f"{name} must be a positive float, got {value!r}.")
    full = covariance_type == "full"
    common = (states, mask, num_components, full, reg_covar, max_iter, tol, seed, first_policy)
    if backend == "torch":
        fitted = _fit_torch(*common, chunk_points)
    else:
        fitted = _fit_sklearn(*common, n_jobs)
    return TensorDict(fitted, batch_size=[states.shape[0]])
