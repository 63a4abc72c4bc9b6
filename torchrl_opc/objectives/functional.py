"""Functional pieces of the OPC compression loss (Sec. 4 item 2, eq. 1, App. C).

* :func:`trajectory_log_weights`: the unnormalized log importance weight of each
  trajectory, ``lambda_j = LSE_i l'_{i,j} - LSE_i l_{i,j}`` (App. C);
* :func:`gaussian_log_likelihood`: ``log pi(a | s)`` of a diagonal Gaussian policy,
  the per-step term of the trajectory log-likelihoods (App. C);
* :func:`knn_indices`: the ``k`` nearest particles of every particle, itself
  included, found once with a k-d tree and reusable across gradient steps;
* :func:`knn_kl_divergence`: the importance sampling k-NN estimator of
  ``KL(f || f')`` (eq. 1, Ajgl & Simandl, 2011), differentiable in the log weights;
* :func:`effective_sample_size`: ``1 / sum_j w_j^2`` of the self-normalized weights;
* :func:`two_sample_knn_kl_divergence`: the two-sample k-NN estimator of
  ``KL(p || q)`` from samples of both (Wang, Kulkarni & Verdu, 2009), free of
  importance weights: the yardstick compression is judged by on rollouts.

Everything stays in log space until the very end (App. C), so per-trajectory
log-likelihoods in the thousands (1,000-step Hopper trajectories) neither
underflow nor overflow.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = [
    "effective_sample_size",
    "gaussian_log_likelihood",
    "knn_indices",
    "knn_kl_divergence",
    "trajectory_log_weights",
    "two_sample_knn_kl_divergence",
]


def _check_float_tensor(name: str, value: object, ndim: int, shape_doc: str) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}.")
    if value.ndim != ndim or not value.is_floating_point():
        raise ValueError(
            f"{name} must be a float tensor {shape_doc}, got {value.dtype} {list(value.shape)}."
        )
    return value


def _check_k(k: object, num_particles: int) -> int:
    if isinstance(k, bool) or not isinstance(k, int):
        raise TypeError(f"k must be an int, got {type(k).__name__}.")
    if not 1 <= k <= num_particles:
        raise ValueError(f"k must be in [1, {num_particles}] (the number of particles), got {k}.")
    return k


def trajectory_log_weights(
    log_prob_target: torch.Tensor, log_prob_behavior: torch.Tensor
) -> torch.Tensor:
    """Unnormalized log importance weights of trajectories under two policy mixtures (App. C).

    With ``l'_{i,j}`` the log-likelihood of trajectory ``tau_j`` under the ``i``-th
    target (reconstructed) policy and ``l_{i,j}`` the one under the ``i``-th
    behavior (original) policy, each ``sum_t log pi(a_t^j | s_t^j)`` over the
    valid steps of ``tau_j``, the log of the unnormalized weight
    ``w_j = sum_i p(tau_j | theta'_i) / sum_i p(tau_j | theta_i)`` (Sec. 4 item 2) is

    ``lambda_j = LSE_i(l'_{i,j}) - LSE_i(l_{i,j})``,

    computed with :func:`torch.logsumexp`, never leaving log space. The dynamics
    and initial-state terms cancel in the ratio. The sums (not means) over the
    policies differ from the uniform-mixture density ratio by the constant
    ``P / P'``, which self-normalization removes.

    App. C's computation is spread over three functions; this one is its middle:

    1. ``l_{i,j} = sum_t log pi_i(a_t^j | s_t^j)``: :func:`gaussian_log_likelihood`
       gives each step's term, and
       :class:`~torchrl_opc.objectives.OccupancyKLLoss` sums them over the valid
       steps of each trajectory (``behavior_log_prob`` for the originals, the
       same sum under the reconstructions for ``l'``);
    2. ``lambda_j = LSE_i l'_{i,j} - LSE_i l_{i,j}``: here;
    3. the self-normalization ``w_j = exp(lambda_j - LSE_n lambda_n)``, over
       the particles, each carrying its trajectory's ``lambda_j``: inside
       :func:`knn_kl_divergence` (its ``+ LSE_n(lambda_n)`` term with
       ``self_normalized=True``; the default of ``OccupancyKLLoss`` divides the
       ratios by the number of particles instead) and
       :func:`effective_sample_size` (a softmax), so the weights are
       exponentiated only there, at the very end.

    Args:
        log_prob_target: ``[P', num_trajectories]`` log-likelihoods of the
            trajectories under the ``P'`` target policies.
        log_prob_behavior: ``[P, num_trajectories]`` log-likelihoods of the same
            trajectories under the ``P`` behavior policies.

    Returns:
        ``[num_trajectories]`` log weights ``lambda_j``, differentiable in both inputs.

    Raises:
        TypeError: if an input is not a tensor.
        ValueError: if an input is not a float ``[*, num_trajectories]`` matrix
            with at least one policy, or the two disagree on
            ``num_trajectories``, dtype or device.

    Examples:
        >>> import torch
        >>> from torchrl_opc.objectives import trajectory_log_weights
        >>> behavior = torch.tensor([[-1000.0, -2.0], [-1000.0, -2.0]])
        >>> target = torch.tensor([[-999.0, -2.0], [-999.0, -2.0]])
        >>> trajectory_log_weights(target, behavior)
        tensor([1., 0.])
    """
    _check_float_tensor("log_prob_target", log_prob_target, 2, "[P', num_trajectories]")
    _check_float_tensor("log_prob_behavior", log_prob_behavior, 2, "[P, num_trajectories]")
    for name, value in (
        ("log_prob_target", log_prob_target),
        ("log_prob_behavior", log_prob_behavior),
    ):
        if value.shape[0] < 1:
            raise ValueError(f"{name} must hold at least one policy, got {list(value.shape)}.")
    if log_prob_target.shape[1] != log_prob_behavior.shape[1]:
        raise ValueError(
            "log_prob_target and log_prob_behavior must have the same number of trajectories, "
            f"got {list(log_prob_target.shape)} and {list(log_prob_behavior.shape)}."
        )
    if log_prob_target.dtype != log_prob_behavior.dtype:
        raise ValueError(
            "log_prob_target and log_prob_behavior must have the same dtype, "
            f"got {log_prob_target.dtype} and {log_prob_behavior.dtype}."
        )
    if log_prob_target.device != log_prob_behavior.device:
        raise ValueError(
            "log_prob_target and log_prob_behavior must be on the same device, "
            f"got {log_prob_target.device} and {log_prob_behavior.device}."
        )
    return torch.logsumexp(log_prob_target, dim=0) - torch.logsumexp(log_prob_behavior, dim=0)


def gaussian_log_likelihood(
    action: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
) -> torch.Tensor:
    """Log-density of ``action`` under diagonal Gaussians, summed over the last dimension.

    ``log pi(a | s) = sum_d [-(a_d - mu_d)^2 / (2 sigma_d^2) - log sigma_d - log(2 pi) / 2]``,
    the per-step term of the trajectory log-likelihoods ``l_{i,j}`` of App. C.

    Args:
        action: ``[..., A]`` actions (broadcast against ``mean``).
        mean: ``[..., A]`` means.
        log_std: ``[..., A]`` log standard deviations (broadcast against ``mean``).

    Returns:
        ``[...]`` log-densities, differentiable in every input.

    Examples:
        >>> import math, torch
        >>> from torchrl_opc.objectives import gaussian_log_likelihood
        >>> lp = gaussian_log_likelihood(torch.zeros(1), torch.zeros(1), torch.zeros(1))
        >>> round(lp.item(), 4) == round(-0.5 * math.log(2 * math.pi), 4)
        True
    """
    z = (action - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def knn_indices(
    particles: torch.Tensor, k: int, *, workers: int = -1, backend: str = "auto"
) -> torch.Tensor:
    """The ``k`` nearest particles of every particle, the particle itself included.

    This is the neighbor set ``N_i^k`` of eq. 1 under MEPOL's convention (Mutti
    et al., 2021): ``x_i`` is its own first neighbor, followed by its ``k - 1``
    nearest other particles in increasing Euclidean distance. The search runs
    once, in float64 (float32 distances can be off by several hundredths), and
    the result can be reused by :func:`knn_kl_divergence` for every gradient
    step on the same particles. The particles carry no gradient through the
    neighbor choice.

    Two exact searches give the same neighbors (up to the order of exact ties):
    :class:`scipy.spatial.cKDTree` on the host (``backend="tree"``, for CPU
    tensors) and a brute-force search on the particles' device
    (``backend="torch"``, for any other: :func:`torch.cdist` without the
    matrix-product shortcut, then :func:`torch.topk`, over chunks of rows that
    keep each distance block near 256 MiB).

    Args:
        particles: ``[N, d]`` float particles (e.g. the states of all trajectories,
            flattened over time).
        k: neighbors per particle, itself included (``1 <= k <= N``).
        workers: parallel workers of the tree query (``-1``: all cores).
        backend: ``"auto"`` (the tree for CPU tensors, the on-device search for
            others), ``"tree"`` or ``"torch"``.

    Returns:
        ``[N, k]`` int64 indices on ``particles.device``; row ``i`` starts with ``i``.

    Raises:
        TypeError: if ``particles`` is not a tensor or ``k`` / ``workers`` not an int.
        ValueError: if ``particles`` is not a finite float ``[N, d]`` matrix or ``k``
            is out of range.

    Examples:
        >>> import torch
        >>> from torchrl_opc.objectives import knn_indices
        >>> knn_indices(torch.tensor([[0.0], [1.0], [3.0], [3.5]]), k=2).tolist()
        [[0, 1], [1, 0], [2, 3], [3, 2]]
    """
    from scipy.spatial import cKDTree

    _check_float_tensor("particles", particles, 2, "[N, d]")
    if particles.shape[0] < 1 or particles.shape[1] < 1:
        raise ValueError(
            f"particles must have shape [N, d] with N, d >= 1, got {list(particles.shape)}."
        )
    if not torch.isfinite(particles).all():
        raise ValueError("particles must be finite.")
    num = particles.shape[0]
    _check_k(k, num)
    if isinstance(workers, bool) or not isinstance(workers, int):
        raise TypeError(f"workers must be an int, got {type(workers).__name__}.")
    if backend not in KNN_BACKENDS:
        raise ValueError(f"backend must be one of {KNN_BACKENDS}, got {backend!r}.")
    if backend == "torch" or (backend == "auto" and particles.device.type != "cpu"):
        idx = _brute_force_knn(particles.detach().to(torch.float64), k)
    else:
        data = particles.detach().cpu().to(torch.float64).numpy()
        _, found = cKDTree(data).query(data, k=k, workers=workers)
        idx = torch.from_numpy(np.asarray(found, dtype=np.int64).reshape(num, k))
    # Exact duplicates tie with x_i at distance 0 and may push it out of its own row:
    # make x_i the first neighbor in every row (dropping the farthest one if absent).
    rows = torch.arange(num, device=idx.device)[:, None]
    missing = ~(idx == rows).any(dim=1)
    idx[missing, -1] = rows[missing, 0]
    order = torch.sort((idx != rows).to(torch.int8), dim=1, stable=True).indices
    return idx.gather(1, order).to(particles.device)


KNN_BACKENDS = ("auto", "tree", "torch")
"""The neighbor searches of :func:`knn_indices`."""

_KNN_BLOCK_BYTES = 2**28


def _brute_force_knn(points: torch.Tensor, k: int) -> torch.Tensor:
    """``[N, k]`` indices of each point's ``k`` nearest points (itself among them), exact.

    Float64 distances computed directly (no matrix-product shortcut), by chunks of rows.
    """
    num = points.shape[0]
    rows = max(1, _KNN_BLOCK_BYTES // (8 * num))
    chunks = []
    for start in range(0, num, rows):
        distances = torch.cdist(
            points[start : start + rows], points, compute_mode="donot_use_mm_for_euclid_dist"
        )
        chunks.append(distances.topk(k, dim=1, largest=False, sorted=True).indices)
    return torch.cat(chunks)


def knn_kl_divergence(
    particles: torch.Tensor | None,
    log_weights: torch.Tensor,
    k: int | None = None,
    neighbors: torch.Tensor | None = None,
    *,
    self_normalized: bool = True,
    particle_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Importance sampling k-NN estimator of ``KL(f || f')`` (eq. 1, Ajgl & Simandl, 2011).

    For ``N`` particles ``x_i ~ f`` with self-normalized importance weights
    ``w_j = (f'(x_j) / f(x_j)) / sum_n (f'(x_n) / f(x_n))``,

    ``D = 1/N sum_i ln[(k / N) / sum_{j in N_i^k} w_j]``,

    where ``N_i^k`` holds the ``k`` nearest particles of ``x_i``, ``x_i`` itself
    included (:func:`knn_indices`). The weights are normalized over the particles
    inside, in log space: ``D = ln k - ln N - mean_i LSE_{j in N_i^k}(lambda_j) +
    LSE_n(lambda_n)``, so ``log_weights`` may be unnormalized and huge. Each
    particle carries the log weight of the trajectory that produced it (Sec. 4
    item 2), e.g. ``trajectory_log_weights(...).repeat_interleave(lengths)``;
    with all weights equal the estimate is exactly 0, whatever the trajectory
    lengths. The result is differentiable in ``log_weights`` (the neighbors are
    fixed).

    With ``self_normalized=False`` the weights are the density ratios themselves
    divided by ``N`` (``w_j = exp(lambda_j) / N``, so ``log_weights`` must then
    be the exact log ratios ``ln f'(x_j) / f(x_j)``), which gives
    ``D = ln k - mean_i LSE_{j in N_i^k}(lambda_j)``: still exactly 0 when every
    ratio is 1, but no longer invariant to a common shift of the log weights.
    Self-normalization cannot tell a target that matches ``f`` from one that
    is *equally far* from every particle (every weight equally small), and a
    loss built on it can be lowered that way; the unnormalized form cannot.

    With ``particle_weights`` ``v`` (positive, normalized inside to
    ``vbar``) the particles represent ``f`` with those weights instead of
    ``1/N`` each, and the k-NN densities weigh their neighbors the same way:
    ``D = sum_i vbar_i ln[sum_{j in N_i^k} v_j / sum_{j in N_i^k} v_j w_j]``
    (``w_j = exp(lambda_j)`` unnormalized, or normalized to
    ``sum_n vbar_n w_n = 1``). Equal ``v`` give the estimate above; any ``v``
    gives exactly 0 with equal log weights (unnormalized: with zero ones).
    :class:`~torchrl_opc.objectives.OccupancyKLLoss` weighs each policy's
    particles by ``1 / (P x its number of particles)``: the uniform mixture of
    the policies' occupancies, ``d_Psi = 1/M sum_i d_pi_i`` (Sec. 3), whatever
    their episode lengths.

    Args:
        particles: ``[N, d]`` particles, used to find the neighbors when
            ``neighbors`` is not given; may be ``None`` otherwise.
        log_weights: ``[N]`` unnormalized log importance weights, one per particle.
        k: neighbors per particle, itself included; inferred from ``neighbors``
            when omitted, and required without it.
        neighbors: ``[N, k]`` int64 indices from :func:`knn_indices`, computed once
            and reused across steps.
        self_normalized: normalize the weights over the particles (eq. 1), or
            divide the ratios by ``N``.
        particle_weights: ``[N]`` positive finite weights of the particles as
            samples of ``f`` (not differentiated); ``None``: ``1/N`` each.

    Returns:
        A scalar tensor, the estimate of ``KL(f || f')``, in the dtype of
        ``log_weights``.

    Raises:
        TypeError: if an argument has the wrong type.
        ValueError: if the shapes disagree or neither ``particles`` nor
            ``neighbors`` is given.

    Examples:
        >>> import torch
        >>> from torchrl_opc.objectives import knn_indices, knn_kl_divergence
        >>> gen = torch.Generator().manual_seed(0)
        >>> states = torch.randn(50, 2, generator=gen)  # 2 trajectories: 20 + 30 steps
        >>> lengths = torch.tensor([20, 30])
        >>> nbrs = knn_indices(states, k=5)
        >>> equal = torch.zeros(2).repeat_interleave(lengths)
        >>> knn_kl_divergence(states, equal, neighbors=nbrs).item()
        0.0
        >>> lam = torch.tensor([0.0, 1.0], requires_grad=True)
        >>> loss = knn_kl_divergence(None, lam.repeat_interleave(lengths), neighbors=nbrs)
        >>> loss.backward()
        >>> bool(loss > 0), lam.grad.shape
        (True, torch.Size([2]))
    """
    if not isinstance(log_weights, torch.Tensor):
        raise TypeError(f"log_weights must be a torch.Tensor, got {type(log_weights).__name__}.")
    if log_weights.ndim != 1 or not log_weights.is_floating_point() or not len(log_weights):
        raise ValueError(
            f"log_weights must be a float tensor [N] with N >= 1, "
            f"got {log_weights.dtype} {list(log_weights.shape)}."
        )
    num = log_weights.shape[0]
    if particles is not None:
        _check_float_tensor("particles", particles, 2, "[N, d]")
        if particles.shape[0] != num:
            raise ValueError(
                f"particles must have one row per log weight ({num}), got {list(particles.shape)}."
            )
    if neighbors is None:
        if particles is None:
            raise ValueError("particles must be given when neighbors is None.")
        if k is None:
            raise ValueError("k must be given when neighbors is None.")
        neighbors = knn_indices(particles, k)
    else:
        if not isinstance(neighbors, torch.Tensor):
            raise TypeError(f"neighbors must be a torch.Tensor, got {type(neighbors).__name__}.")
        if neighbors.ndim != 2 or neighbors.shape[0] != num or neighbors.dtype != torch.int64:
            raise ValueError(
                f"neighbors must be an int64 tensor [{num}, k], "
                f"got {neighbors.dtype} {list(neighbors.shape)}."
            )
        if k is None:
            k = neighbors.shape[1]
        _check_k(k, num)
        if neighbors.shape[1] != k:
            raise ValueError(f"neighbors must have k = {k} columns, got {neighbors.shape[1]}.")
        if neighbors.numel() and (neighbors.min() < 0 or neighbors.max() >= num):
            raise ValueError(f"neighbors must hold indices in [0, {num}).")
        neighbors = neighbors.to(log_weights.device)
    if particle_weights is not None:
        return _weighted_knn_kl(log_weights, neighbors, particle_weights, self_normalized)
    # ln k and ln N as logsumexp computes them, so that zero log weights give exactly 0
    zeros = log_weights.new_zeros(num)
    log_k, log_n = torch.logsumexp(zeros[:k], dim=0), torch.logsumexp(zeros, dim=0)
    if not self_normalized:
        return (log_k - torch.logsumexp(log_weights[neighbors], dim=1)).mean()
    # Shifting by the (detached) maximum changes nothing mathematically and makes equal
    # weights exactly zero, so both log-sum-exps below are exactly ln k and ln N.
    shifted = log_weights - log_weights.detach().max()
    log_norm = torch.logsumexp(shifted, dim=0)  # ln sum_n wbar_n
    log_mass = torch.logsumexp(shifted[neighbors], dim=1)  # ln sum_{j in N_i^k} wbar_j
    return (log_k - log_mass).mean() - (log_n - log_norm)


def _weighted_knn_kl(
    log_weights: torch.Tensor,
    neighbors: torch.Tensor,
    particle_weights: torch.Tensor,
    self_normalized: bool,
) -> torch.Tensor:
    """:func:`knn_kl_divergence` with particles weighted by ``particle_weights``."""
    if not isinstance(particle_weights, torch.Tensor):
        raise TypeError(
            f"particle_weights must be a torch.Tensor, got {type(particle_weights).__name__}."
        )
    if particle_weights.shape != log_weights.shape or not (
        torch.isfinite(particle_weights).all() and (particle_weights > 0).all()
    ):
        raise ValueError(
            f"particle_weights must be positive finite [{log_weights.shape[0]}], "
            f"got {particle_weights.dtype} {list(particle_weights.shape)}."
        )
    log_v = particle_weights.detach().to(log_weights.device, log_weights.dtype).log()
    weight = torch.softmax(log_v, dim=0)  # vbar
    # Both log-sum-exps of a neighborhood run on the same tensors, so equal (zero) log
    # weights give exactly 0; the detached maximum changes nothing mathematically.
    shifted = log_weights - log_weights.detach().max() if self_normalized else log_weights
    log_mass_f = torch.logsumexp(log_v[neighbors], dim=1)  # ln sum_{N_i} v_j
    log_mass_g = torch.logsumexp((log_v + shifted)[neighbors], dim=1)  # ln sum_{N_i} v_j w_j
    out = (weight * (log_mass_f - log_mass_g)).sum()
    if self_normalized:  # w normalized to sum_n vbar_n w_n = 1
        out = out + (torch.logsumexp(log_v + shifted, dim=0) - torch.logsumexp(log_v, dim=0))
    return out


def effective_sample_size(log_weights: torch.Tensor) -> torch.Tensor:
    """Effective sample size ``1 / sum_j w_j^2`` of self-normalized importance weights.

    With ``w = softmax(log_weights)`` it is computed in log space as
    ``exp(2 LSE(lambda) - LSE(2 lambda))``: the number of weights when they are
    equal, ``1`` when one weight dominates. A diagnostic of how far the target
    mixture has drifted from the behavior one (MEPOL stops reusing a batch when
    it drops too low).

    Args:
        log_weights: ``[..., num_weights]`` unnormalized log weights (e.g. one per
            trajectory), normalized over the last dimension.

    Returns:
        ``[...]`` effective sample sizes, in ``[1, num_weights]``.

    Raises:
        TypeError: if ``log_weights`` is not a tensor.
        ValueError: if ``log_weights`` is not a float tensor with a non-empty last
            dimension.

    Examples:
        >>> import torch
        >>> from torchrl_opc.objectives import effective_sample_size
        >>> effective_sample_size(torch.zeros(4)).item()
        4.0
        >>> effective_sample_size(torch.tensor([0.0, -1000.0, -1000.0])).item()
        1.0
    """
    if not isinstance(log_weights, torch.Tensor):
        raise TypeError(f"log_weights must be a torch.Tensor, got {type(log_weights).__name__}.")
    if log_weights.ndim < 1 or not log_weights.is_floating_point() or not log_weights.shape[-1]:
        raise ValueError(
            f"log_weights must be a float tensor [..., num_weights] with num_weights >= 1, "
            f"got {log_weights.dtype} {list(log_weights.shape)}."
        )
    shifted = log_weights - log_weights.detach().amax(dim=-1, keepdim=True)
    return torch.exp(2 * torch.logsumexp(shifted, dim=-1) - torch.logsumexp(2 * shifted, dim=-1))


def two_sample_knn_kl_divergence(
    samples_p: torch.Tensor, samples_q: torch.Tensor, k: int = 1, *, workers: int = -1
) -> torch.Tensor:
    """Two-sample k-NN estimator of ``KL(p || q)`` (Wang, Kulkarni & Verdu, 2009, eq. 5).

    With ``n`` samples ``x_i ~ p`` and ``m`` samples ``y_j ~ q`` in ``R^d``, let
    ``rho_k(i)`` be the distance from ``x_i`` to its ``k``-th nearest neighbor
    among the other ``x``'s and ``nu_k(i)`` the distance to its ``k``-th nearest
    neighbor among the ``y``'s; then

    ``D = d / n * sum_i ln(nu_k(i) / rho_k(i)) + ln(m / (n - 1))``

    is a consistent estimate of ``KL(p || q)``. Unlike eq. 1 it needs samples of
    both distributions and no density ratio, so it measures what rollouts of two
    policy populations actually visit. The estimator assumes continuous
    densities: an exactly repeated sample (a neighbor at distance 0) has no
    finite log ratio and is refused, so smooth samples with ties first
    (:func:`~torchrl_opc.evaluation.occupancy_divergences` adds a small
    Gaussian jitter). Neighbors are found in float64 with
    :class:`scipy.spatial.cKDTree`.

    Args:
        samples_p: ``[n, d]`` samples of ``p`` (``n > k``).
        samples_q: ``[m, d]`` samples of ``q`` (``m >= k``).
        k: the neighbor rank.
        workers: parallel workers of the tree queries (``-1``: all cores).

    Returns:
        A float64 scalar tensor.

    Raises:
        TypeError: if a sample set is not a tensor or ``k`` not an int.
        ValueError: if the sample sets are not finite float ``[*, d]`` matrices
            of the same ``d``, ``k`` is out of range, or a ``k``-th neighbor
            lies at distance 0 (repeated samples).

    Examples:
        >>> import torch
        >>> from torchrl_opc.objectives import two_sample_knn_kl_divergence
        >>> gen = torch.Generator().manual_seed(0)
        >>> p = torch.randn(20_000, 1, generator=gen)
        >>> q = torch.randn(20_000, 1, generator=gen) * 2  # KL = ln 2 + 1/8 - 1/2 = 0.318
        >>> round(two_sample_knn_kl_divergence(p, q, k=5).item(), 2)
        0.32
    """
    from scipy.spatial import cKDTree

    for name, value in (("samples_p", samples_p), ("samples_q", samples_q)):
        _check_float_tensor(name, value, 2, "[num_samples, d]")
        if not torch.isfinite(value).all():
            raise ValueError(f"{name} must be finite.")
    if samples_p.shape[1] != samples_q.shape[1] or samples_p.shape[1] < 1:
        raise ValueError(
            "samples_p and samples_q must have the same dimension d >= 1, "
            f"got {list(samples_p.shape)} and {list(samples_q.shape)}."
        )
    num_p, num_q = samples_p.shape[0], samples_q.shape[0]
    _check_k(k, max(num_p - 1, 0))
    _check_k(k, num_q)
    x = samples_p.detach().cpu().to(torch.float64).numpy()
    y = samples_q.detach().cpu().to(torch.float64).numpy()
    rho = cKDTree(x).query(x, k=[k + 1], workers=workers)[0][:, 0]  # itself first
    nu = cKDTree(y).query(x, k=[k], workers=workers)[0][:, 0]
    for name, dist in (("samples_p", rho), ("samples_q", nu)):
        if not (dist > 0).all():
            raise ValueError(
                f"{int((dist <= 0).sum())} samples of samples_p have their {k}-th neighbor in "
                f"{name} at distance 0 (repeated samples): the estimator needs continuous "
                "samples; jitter them or raise k."
            )
    log_ratio = np.log(nu) - np.log(rho)
    dim = x.shape[1]
    value = dim * log_ratio.mean() + np.log(num_q / (num_p - 1))
    return torch.tensor(value, dtype=torch.float64)
