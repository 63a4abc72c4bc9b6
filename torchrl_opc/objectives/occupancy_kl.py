"""TorchRL losses of latent behavior compression: OPC's occupancy KL and APC's action KL.

* :class:`OccupancyKLLoss`: OPC's ``L_B = KL(d_psi || d_psi_hat)`` between the state
  occupancies of a mini-batch of original policies ``psi`` and of their
  reconstructions ``psi_hat = g(f(psi))`` (Sec. 4 item 2, eq. 1, App. C, Alg. 1),
  estimated with the importance sampling k-NN estimator on the batch's trajectories;
* :class:`ActionKLLoss`: APC's baseline ``L_B = E_theta[KL(pi_theta || pi_g(f(theta)))]``
  (Sec. 3 item 2), the closed-form KL between the Gaussian action distributions
  of each original policy and its reconstruction at sampled states.

Both follow TorchRL's :class:`~torchrl.objectives.LossModule` conventions: the
input keys are configurable with :meth:`set_keys` and listed in ``in_keys``,
``forward`` returns a ``TensorDict`` whose ``loss_*`` entries are to be
optimized (summed) and whose other entries are detached diagnostics, all
listed in ``out_keys`` (so ``select_out_keys`` works), and ``forward`` can be
called with keyword tensors instead of a ``TensorDict`` (``@dispatch``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn
from torch.distributions import kl_divergence
from torchrl.objectives import LossModule
from torchrl.objectives.utils import _reduce

from torchrl_opc._checks import (
    available_memory,
    check_bool,
    check_finite_float,
    check_positive_int,
)
from torchrl_opc.data.trajectory_store import MASK_KEY
from torchrl_opc.modules.autoencoder import PolicyAutoencoder
from torchrl_opc.modules.policy import PolicyPopulation, PolicySpec
from torchrl_opc.objectives._keys import LossKeysMixin
from torchrl_opc.objectives.functional import (
    effective_sample_size,
    gaussian_log_likelihood,
    knn_indices,
    knn_kl_divergence,
    trajectory_log_weights,
)

__all__ = ["ACTION_STD_CHOICES", "DEFAULT_BANDWIDTH", "ActionKLLoss", "OccupancyKLLoss"]


class _Trajectories(NamedTuple):
    """The scored steps and the particles of a ``[P, n, T]`` batch, flattened."""

    params: torch.Tensor  # [P, num_params]
    states: torch.Tensor  # [S, obs_dim]: the scored steps (likelihood stride), trajectory-major
    actions: torch.Tensor  # [S, action_dim]
    traj_ids: torch.Tensor  # [S] trajectory of each scored step, in [0, num_traj)
    particles: torch.Tensor  # [N, obs_dim] normalized states of the particles (particle stride)
    particle_traj: torch.Tensor  # [N] trajectory of each particle
    num_traj: int  # P * n
    # [num_traj] float64, what a trajectory's sum over its scored steps is multiplied by: its
    # valid steps over its scored ones (the sum over every step, estimated), times the mean
    # valid length over its own with length_normalized
    step_scale: torch.Tensor


def _get(tensordict: TensorDictBase, key: NestedKey, name: str) -> torch.Tensor:
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(f"the input tensordict has no entry {key!r} (the {name!r} key).")
    return value


def _get_mask(tensordict: TensorDictBase, key: NestedKey, shape: torch.Size) -> torch.Tensor:
    """The valid-step mask of the trajectory layout, checked to be bool ``[P, n, T]``."""
    mask = _get(tensordict, key, "mask")
    if mask.shape != shape or mask.dtype != torch.bool:
        raise ValueError(
            f"{key!r} must be a bool tensor {list(shape)}, got {mask.dtype} {list(mask.shape)}."
        )
    return mask


def _on_stride(mask: torch.Tensor, stride: int) -> torch.Tensor:
    """``[..., T]`` bool: the steps ``t = 0, stride, 2 stride, ...`` of each trajectory."""
    return (torch.arange(mask.shape[-1], device=mask.device) % stride == 0).expand_as(mask)


def _per_policy(neighbors: torch.Tensor, policy: torch.Tensor, num_policies: int) -> torch.Tensor:
    """``[num_particles, k]`` rows (policy-major) as ``[P, C, k]``, padded with ``-1``."""
    counts = torch.bincount(policy, minlength=num_policies)
    offsets = torch.cumsum(counts, 0) - counts
    position = torch.arange(len(policy), device=policy.device) - offsets[policy]
    out = neighbors.new_full((num_policies, int(counts.max()), neighbors.shape[1]), -1)
    out[policy, position] = neighbors
    return out


def _policy_particle_weights(particle_policy: torch.Tensor, num_policies: int) -> torch.Tensor:
    """``1 / (its policy's number of particles)`` per particle: ``d_Psi``'s equal policy shares."""
    counts = torch.bincount(particle_policy, minlength=num_policies).to(torch.float64)
    return counts[particle_policy].reciprocal()


def _check_sizes(autoencoder: nn.Module, spec: PolicySpec) -> None:
    """Refuse, at construction, an autoencoder of policies of another size than ``spec``'s."""
    size = getattr(autoencoder, "num_params", None)
    if isinstance(size, int) and size != spec.num_params:
        raise ValueError(
            f"autoencoder reconstructs policies of {size} parameters, but policy_spec's have "
            f"{spec.num_params}: they are of other architectures or envs."
        )


def _check_params(params: torch.Tensor, key: NestedKey, spec: PolicySpec) -> None:
    if params.ndim != 2 or params.shape[1] != spec.num_params or not params.is_floating_point():
        raise ValueError(
            f"{key!r} must be a float tensor [P, {spec.num_params}], "
            f"got {params.dtype} {list(params.shape)}."
        )
    if params.shape[0] < 1:
        raise ValueError(f"{key!r} must hold at least one policy, got {list(params.shape)}.")
    finite = torch.isfinite(params).all(-1)
    if not finite.all():
        first = int((~finite).nonzero()[0, 0])
        raise ValueError(
            f"{key!r} must be finite, got NaN or infinite parameters in "
            f"{int((~finite).sum())} of {params.shape[0]} policies (first: policy {first})."
        )


def _check_finite_steps(
    values: torch.Tensor,
    key: NestedKey,
    mask: torch.Tensor | None,
    valid: torch.Tensor | None = None,
) -> None:
    """Refuse NaN or infinite ``values`` ``[..., d]`` at the valid steps ``mask`` ``[...]``.

    Padded steps (``mask`` ``False``) are never evaluated and may hold anything.
    ``mask=None`` checks every step. ``valid``, if given, is ``values[mask]``
    already gathered: only it is checked (a fraction of a padded batch), and
    the whole of ``values`` only to name the first bad step.
    """
    if valid is not None and bool(torch.isfinite(valid).all()):
        return
    bad = ~torch.isfinite(values).all(-1)
    if mask is not None:
        bad &= mask
    if bad.any():
        where = [int(i) for i in bad.nonzero()[0]]
        raise ValueError(
            f"{key!r} must be finite at the valid steps, got NaN or infinite values at "
            f"{int(bad.sum())} of them (first at index {where} of {list(bad.shape)}); "
            "padded steps (mask False) may hold anything."
        )


def _check_memory(num_activations: int, device: torch.device) -> None:
    """Refuse a mini-batch whose likelihood pass cannot fit in memory, before allocating it.

    Every reconstruction scores every valid step (``P x P x n x T`` policy
    evaluations), so memory grows with the square of the batch size; the pass
    holds about three float32 hidden activations per evaluation, on ``device``.
    """
    needed = 3 * 4 * num_activations
    available = available_memory(device)
    if available is not None and needed > available:
        raise MemoryError(
            f"this mini-batch's likelihood pass needs ~{needed / 2**30:.1f} GiB (every one of "
            f"its P reconstructions scores every valid step: P^2 x n x T policy evaluations), "
            f"{available / 2**30:.1f} GiB are available on {device}: lower batch_size or the "
            "trajectories per policy."
        )


REDUCTIONS = ("mean", "sum", "none")
"""TorchRL's reductions of a loss's per-sample (here: per-policy) terms."""


def _check_reduction(reduction: object) -> str:
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}.")
    return reduction


def _reconstruct(autoencoder: nn.Module, params: torch.Tensor) -> torch.Tensor:
    recon = autoencoder(params)
    if recon.shape != params.shape:
        raise ValueError(
            f"the autoencoder must return a tensor of the shape of its input "
            f"{list(params.shape)}, got {list(recon.shape)}."
        )
    return recon


ACTION_STD_CHOICES = ("fixed", "original", "policy")
"""The likelihoods :class:`OccupancyKLLoss` can score trajectories with (``action_std``)."""

DEFAULT_BANDWIDTH = 0.1
"""Default kernel std of ``action_std="fixed"``, in the policies' action units (``[-1, 1]``)."""


class OccupancyKLLoss(LossKeysMixin, LossModule):
    """OPC's mixture-occupancy loss ``KL(d_psi || d_psi_hat)`` (Sec. 4 item 2, eq. 1, Alg. 1).

    For a mini-batch of ``P`` original policies ``psi`` with ``n`` trajectories
    each (``num_trajectories = P * n`` in all), the reconstructions are
    ``psi_hat = autoencoder(psi)``. Every trajectory ``tau_j`` is scored by every
    policy: ``l_{i,j} = sum_t log pi_{psi_i}(a_t | s_t)`` over *all* its valid
    steps (original policies, no gradient) and ``l'_{i,j}`` the same under
    ``psi_hat_i`` (with gradient into the autoencoder), both ``[P, num_trajectories]``. The
    trajectory log weights ``lambda = trajectory_log_weights(l', l)`` (App. C)
    are given to every particle of their trajectory, and ``knn_kl_divergence``
    over the particles gives the estimate of eq. 1. The particles are the valid
    states, every ``particle_stride``-th step of each trajectory, in the
    policies' normalized units (the fixed-bound normalizer: raw reacher or
    hopper neighbors would be dominated by joint velocities). Each policy's
    particles share the weight ``1 / P`` (``particle_weights`` of
    ``knn_kl_divergence``): ``d_psi`` is the uniform mixture of the policies'
    occupancies (Sec. 3), so a hopper that stands for 1,000 steps counts as
    much as one that falls after 20 (pooling the steps would let the long
    episodes dominate the loss). With a perfect reconstruction all weights
    are equal and the loss is exactly 0.

    **Why these defaults.** The paper scores trajectories with a Gaussian
    around each policy's mean action but does not say which std (App. D). Its
    literal choice (``action_std="policy"``, each policy's own std) can be
    gamed: reconstructed log-stds at their bound make every ``l'`` nearly
    constant, whatever the reconstructions do; so the default is one fixed
    kernel, ``bandwidth``, for originals and reconstructions alike. Eq. 1's
    self-normalized weights are blind to a common factor (a reconstruction
    equally wrong on every trajectory scores near 0), so the default uses the
    mixture density ratios themselves (``self_normalized=False``), still 0 at
    a perfect reconstruction.

    Once the weights are degenerate, a particle's term grows with its
    trajectory's log-likelihood gap, hence with its length: a hopper standing
    for 1,000 steps would pull 25 times harder than one falling after 40, and
    the autoencoder would make most hoppers stand. ``length_normalized=True``
    tempers each trajectory's likelihood to the batch's mean length so each
    policy pulls by its share (no longer eq. 1's weight; ``False`` gives
    that; do not combine it with ``self_normalized=True``). These defaults
    were chosen by the rollout yardstick
    (:func:`~torchrl_opc.evaluation.compression_yardstick`) on all three envs;
    the measurements, and what a healthy run logs, are in
    ``sota-implementations/compression/README.md``.

    The neighbor search and the original policies' likelihoods depend on the
    batch only, not on the autoencoder, so in Alg. 1 they are computed once per
    mini-batch and reused across the ``I`` inner gradient steps, as TorchRL's
    losses reuse a value estimator's advantage: :meth:`prepare` writes them into
    the batch (``neighbors`` and ``behavior_log_prob`` below), and ``forward``
    reads them when present and computes them when absent. The loss keeps no
    per-batch state; prepare the batch again after changing it or the loss's
    settings.

    The input is a mini-batch of :func:`~torchrl_opc.data.policy_dataset`,
    one item per policy (its parameters and its stored trajectories), sampled
    without repeats by :class:`~torchrl_opc.data.DistinctRandomSampler`, or by
    how badly each policy is reconstructed with
    :class:`~torchrl_opc.data.DistinctPrioritizedSampler`: ``forward`` writes
    each policy's per-policy KL under the ``priority`` key (as TorchRL's
    losses write ``td_error``), and a batch carrying importance weights
    (``priority_weight``) is corrected with them, as prioritized replay
    corrects its per-sample losses: the per-policy term becomes their
    weighted mean (TorchRL's weighted reduction), and the mixture
    ``d_psi`` of eq. 1 weighs each policy's particles by its weight instead
    of ``1 / P`` (the self-normalized importance estimate of the uniform
    mixture over the whole dataset from a prioritized mini-batch).

    Args:
        autoencoder: the policy autoencoder ``g o f``; any ``nn.Module`` mapping
            ``[P, num_params]`` to ``[P, num_params]`` works.
        policy_spec: the architecture of the policies.

    Keyword Args:
        k: neighbors per particle, itself included (the paper uses 30). Must
            not exceed the number of particles of a batch.
        action_std: the likelihood's std: ``"fixed"`` (``bandwidth``, for
            originals and reconstructions alike), ``"original"`` (the original
            policy's state-dependent std, reused for its reconstruction) or
            ``"policy"`` (each policy's own std; paper-literal, gameable, above).
        bandwidth: the kernel std of ``"fixed"``, in action units (the
            actions lie in ``[-1, 1]``).
        particle_stride: keep every ``particle_stride``-th valid step of each
            trajectory as a particle (``t = 0, s, 2s, ...``).
        likelihood_stride: score every ``likelihood_stride``-th valid step of
            each trajectory (``t = 0, s, 2s, ...``) and scale each trajectory's
            sum by its valid steps over its scored ones: an estimate of the
            sum over every step (exact for 1, the default) at a
            ``1 / likelihood_stride`` share of the cost of the likelihoods,
            which dominate a training step.
        self_normalized: self-normalize the importance weights over the
            particles (eq. 1, paper-literal), or (default) use the mixture
            density ratios divided by the number of particles (see
            :func:`~torchrl_opc.objectives.knn_kl_divergence` and above).
        length_normalized: scale each trajectory's log-likelihoods ``l_{i,j}``
            and ``l'_{i,j}`` by ``mean_length / length_j`` (the batch's mean valid
            length over the trajectory's): every trajectory's likelihood gap on
            the scale of a trajectory of mean length (default, above); ``False``
            sums over the steps as eq. 1 does. With trajectories of equal
            length the two are the same.
        per_policy_weight: the weight ``beta`` of a per-policy term added to
            eq. 1's mixture term (``loss_per_policy_kl``, :meth:`per_policy_kl`):
            each reconstruction against its own original on the original's
            trajectories. 0 (default) is the paper's mixture-only loss, which
            lets a reconstruction stand in for any policy of the batch, and so
            loses the rare behaviors (``sota-implementations/compression/README.md``).
        reduction: how the per-policy term is reduced over the batch's
            policies, as TorchRL's losses reduce their per-sample terms:
            ``"mean"`` (default), ``"sum"`` or ``"none"`` (``[P]``). Eq. 1's
            mixture term is one estimate for the whole batch (a KL between two
            mixtures, not a mean of per-policy terms): it is the same whatever
            the reduction.

    Input keys (configurable with :meth:`set_keys`; input batch size ``[P]``):
        * ``params``: ``[P, num_params]`` flat parameters of the original policies.
        * ``observation``: ``[P, n, T, obs_dim]`` states ``s_t`` of each policy's
          ``n`` trajectories (padded to ``T`` steps).
        * ``action``: ``[P, n, T, action_dim]`` actions ``a_t`` taken in them.
        * ``mask``: ``[P, n, T]`` bool, ``True`` on valid (non-padded) steps
          (TorchRL's ``("collector", "mask")``); the padded steps are never
          evaluated, so they may hold anything.

    Output entries (``out_keys``):
        * ``loss_occupancy_kl``: the differentiable estimate of eq. 1.
        * ``loss_per_policy_kl``: ``per_policy_weight`` times the mean over
          the batch's policies of :meth:`per_policy_kl` (reduced by
          ``reduction``; weighted by ``priority_weight`` when present;
          differentiable; a detached 0 when the weight is 0).
        * ``per_policy_kl``: the plain mean over the batch's policies of
          :meth:`per_policy_kl`, the trajectory KL between each original and
          its reconstruction (detached).
        * ``effective_sample_size``: ``1 / sum_j w_j^2`` of the ``P * n``
          trajectory weights (detached).
        * ``num_particles``: the number of particles (detached).
        * ``mean_action_error``: root mean square of ``mean_hat_i(s_t) - a_t``
          over the valid steps of each reconstruction's own policy (detached).
        * ``log_std_at_bound``: the fraction of those steps' reconstructed
          log-stds within 1 % of the log-std range of a bound (detached).
        * ``own_match_fraction``: the fraction of the ``P * n`` trajectories
          whose most likely reconstruction (``argmax_i l'_{i,j}``) is their own
          policy's (detached): 1 at a perfect reconstruction, about ``1 / P``
          when the reconstructions cover the batch as a set but not policy by
          policy, which the mixture objective allows (a permutation of the
          batch scores 0).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.modules import PolicySpec
        >>> from torchrl_opc.modules.autoencoder import PolicyAutoencoder
        >>> from torchrl_opc.objectives import OccupancyKLLoss
        >>> _ = torch.manual_seed(0)
        >>> spec = PolicySpec(obs_low=(-1.0, -1.0), obs_high=(1.0, 1.0), action_dim=1, hidden=(4,))
        >>> P, n, T = 3, 2, 10  # 3 policies, 2 trajectories each, 10 steps
        >>> td = TensorDict(
        ...     params=torch.randn(P, spec.num_params),
        ...     observation=torch.rand(P, n, T, 2) * 2 - 1,
        ...     action=torch.rand(P, n, T, 1) * 2 - 1,
        ...     collector=TensorDict(mask=torch.ones(P, n, T, dtype=torch.bool)),
        ...     batch_size=[P],
        ... )
        >>> ae = PolicyAutoencoder(spec.num_params, latent_dim=2)
        >>> loss_fn = OccupancyKLLoss(ae, spec, k=5, particle_stride=2)
        >>> loss_fn.in_keys
        ['params', 'observation', 'action', ('collector', 'mask')]
        >>> td = loss_fn.prepare(td)  # neighbors and original likelihoods, once per batch
        >>> for _ in range(2):  # the I inner steps of Alg. 1
        ...     out = loss_fn(td)
        ...     out["loss_occupancy_kl"].backward()
        >>> sorted(out.keys()) == sorted(loss_fn.out_keys)
        True
        >>> out["num_particles"].item()  # 6 trajectories x 5 of their 10 steps
        30
        >>> bool(torch.isfinite(out["loss_occupancy_kl"]))
        True

        Called with keyword tensors, it returns the ``out_keys`` values:

        >>> _ = loss_fn.select_out_keys("loss_occupancy_kl")
        >>> loss = loss_fn(
        ...     params=td["params"], observation=td["observation"], action=td["action"],
        ...     collector_mask=td["collector", "mask"],
        ... )
        >>> torch.equal(loss, out["loss_occupancy_kl"])
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            params: flat parameters of the original policies, ``[P, num_params]``.
            observation: states of the trajectories, ``[P, n, T, obs_dim]``.
            action: actions of the trajectories, ``[P, n, T, action_dim]``.
            mask: valid steps, ``[P, n, T]`` bool.
            neighbors: written by :meth:`prepare`, read when present: the
                ``k`` nearest particles of each particle, ``[P, C, k]`` int64
                (policy ``i``'s particles in order, padded with ``-1`` to the
                most particles ``C`` of a policy).
            behavior_log_prob: written by :meth:`prepare` (but with
                ``action_std="original"``), read when present: the
                trajectories' log-likelihoods under the originals, float64
                ``[P, num_trajectories]``.
            priority: written by ``forward`` (TorchRL's ``td_error``
                convention): each policy's :meth:`per_policy_kl`, ``[P]``
                float64, detached, clamped at 0: the priority a prioritized
                sampler (:class:`~torchrl_opc.data.DistinctPrioritizedSampler`)
                is updated with.
            priority_weight: read when present (and ``use_prioritized_weights``
                is not ``False``, TorchRL's rule): ``[P]`` importance weights of
                the batch's policies (a prioritized sampler's
                ``"priority_weight"``), see the class docstring.
        """

        params: NestedKey = "params"
        observation: NestedKey = "observation"
        action: NestedKey = "action"
        mask: NestedKey = MASK_KEY
        neighbors: NestedKey = "knn_neighbors"
        behavior_log_prob: NestedKey = "behavior_log_prob"
        priority: NestedKey = "td_error"
        priority_weight: NestedKey = "priority_weight"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    DEFAULT_OUT_KEYS = (
        "loss_occupancy_kl",
        "loss_per_policy_kl",
        "per_policy_kl",
        "effective_sample_size",
        "num_particles",
        "mean_action_error",
        "log_std_at_bound",
        "own_match_fraction",
    )

    def __init__(
        self,
        autoencoder: PolicyAutoencoder | nn.Module,
        policy_spec: PolicySpec,
        *,
        k: int = 30,
        action_std: str = "fixed",
        bandwidth: float = DEFAULT_BANDWIDTH,
        particle_stride: int = 1,
        likelihood_stride: int = 1,
        self_normalized: bool = False,
        length_normalized: bool = True,
        per_policy_weight: float = 0.0,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        if not isinstance(autoencoder, nn.Module):
            raise TypeError(f"autoencoder must be an nn.Module, got {type(autoencoder).__name__}.")
        if not isinstance(policy_spec, PolicySpec):
            raise TypeError(f"policy_spec must be a PolicySpec, got {type(policy_spec).__name__}.")
        _check_sizes(autoencoder, policy_spec)
        if action_std not in ACTION_STD_CHOICES:
            raise ValueError(
                f"action_std must be one of {list(ACTION_STD_CHOICES)}, got {action_std!r}."
            )
        if (
            isinstance(bandwidth, bool)
            or not isinstance(bandwidth, float | int)
            or not math.isfinite(bandwidth)
            or bandwidth <= 0
        ):
            raise ValueError(f"bandwidth must be a finite float > 0, got {bandwidth!r}.")
        self.autoencoder = autoencoder
        self.policy_spec = policy_spec
        self.k = check_positive_int("k", k)
        self.action_std = action_std
        self.bandwidth = float(bandwidth)
        self.particle_stride = check_positive_int("particle_stride", particle_stride)
        self.likelihood_stride = check_positive_int("likelihood_stride", likelihood_stride)
        self.self_normalized = check_bool("self_normalized", self_normalized)
        self.length_normalized = check_bool("length_normalized", length_normalized)
        self.per_policy_weight = check_finite_float(
            "per_policy_weight", per_policy_weight, non_negative=True
        )
        self.reduction = _check_reduction(reduction)

    @property
    def functional(self) -> bool:
        """``False``: the autoencoder is trained in place, a plain module (TorchRL's convention)."""
        return False

    def _input_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.params, keys.observation, keys.action, keys.mask]

    def _trajectories(self, tensordict: TensorDictBase) -> _Trajectories:
        """Validated ``params`` and the valid steps of the batch, flattened."""
        keys = self.tensor_keys
        spec = self.policy_spec
        params = _get(tensordict, keys.params, "params")
        _check_params(params, keys.params, spec)
        num_policies = params.shape[0]
        obs = _get(tensordict, keys.observation, "observation")
        if obs.ndim != 4 or obs.shape[0] != num_policies or obs.shape[-1] != spec.obs_dim:
            raise ValueError(
                f"{keys.observation!r} must have shape [P={num_policies}, n, T, {spec.obs_dim}], "
                f"got {list(obs.shape)}."
            )
        if not obs.is_floating_point():
            raise ValueError(f"{keys.observation!r} must be a float tensor, got {obs.dtype}.")
        action = _get(tensordict, keys.action, "action")
        if action.shape != (*obs.shape[:3], spec.action_dim) or not action.is_floating_point():
            raise ValueError(
                f"{keys.action!r} must be a float tensor "
                f"{[*obs.shape[:3], spec.action_dim]}, got {action.dtype} {list(action.shape)}."
            )
        mask = _get_mask(tensordict, keys.mask, obs.shape[:3])
        num_traj = obs.shape[0] * obs.shape[1]
        flat_mask = mask.reshape(num_traj, -1)
        if not flat_mask.any():
            raise ValueError(f"{keys.mask!r} marks no valid step.")
        # the valid steps, gathered once (trajectory-major, as flat_mask orders them)
        states, actions = obs[mask], action[mask]
        _check_finite_steps(obs, keys.observation, mask, states)
        _check_finite_steps(action, keys.action, mask, actions)
        lengths = flat_mask.sum(1)
        traj_ids = torch.repeat_interleave(torch.arange(num_traj, device=mask.device), lengths)
        particle = _on_stride(flat_mask, self.particle_stride)[flat_mask]
        scored = _on_stride(flat_mask, self.likelihood_stride)[flat_mask]
        lengths = lengths.to(torch.float64)
        num_scored = torch.bincount(traj_ids[scored], minlength=num_traj)
        step_scale = lengths / num_scored.clamp(min=1)  # the sum over every step, estimated
        if self.length_normalized:
            step_scale = step_scale * (lengths[lengths > 0].mean() / lengths.clamp(min=1))
        return _Trajectories(
            params=params,
            states=states[scored],
            actions=actions[scored],
            traj_ids=traj_ids[scored],
            particles=spec.normalize(states[particle]),
            particle_traj=traj_ids[particle],
            num_traj=num_traj,
            step_scale=step_scale,
        )

    def neighbors(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The ``k`` nearest particles of every particle, for reuse across steps.

        The states do not change across the ``I`` inner steps of Alg. 1, so
        neither do their neighbors (:meth:`prepare` writes them into the batch).

        Args:
            tensordict: the input of :meth:`forward`.

        Returns:
            ``[num_particles, k]`` int64 indices into the particles (the valid
            states of ``observation[mask]`` at the particle stride, in order).
        """
        return knn_indices(self._trajectories(tensordict).particles, self.k)

    def _log_likelihoods(
        self,
        data: _Trajectories,
        mean: torch.Tensor,
        log_std: torch.Tensor | None,
    ) -> torch.Tensor:
        """``[P, num_trajectories]`` log-likelihoods from per-step means ``[P, S, A]``.

        Each is the sum over the trajectory's scored steps times its ``step_scale``.
        """
        if log_std is None:  # the fixed kernel
            log_std = mean.new_tensor(math.log(self.bandwidth)).expand_as(mean)
        step = gaussian_log_likelihood(data.actions.to(mean.dtype), mean, log_std)  # [P, S]
        out = step.new_zeros(step.shape[0], data.num_traj, dtype=torch.float64)
        out = out.index_add(1, data.traj_ids, step.to(torch.float64))  # sum over each trajectory
        return out * data.step_scale

    def _behavior(self, data: _Trajectories) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The originals' means, log-stds (``[P, S, A]``) and ``l`` (``[P, num_trajectories]``)."""
        with torch.no_grad():
            population = PolicyPopulation(self.policy_spec, data.params.detach())
            mean, log_std = population.distribution_params(data.states)
            kernel = self._kernel(log_std, log_std)  # an original's own std is its "original"
            return mean, log_std, self._log_likelihoods(data, mean, kernel)

    def _kernel(
        self, log_std: torch.Tensor, behavior_log_std: torch.Tensor | None
    ) -> torch.Tensor | None:
        """The log-std the reconstructions are scored with (``None``: the fixed kernel)."""
        return {"fixed": None, "original": behavior_log_std, "policy": log_std}[self.action_std]

    def _target(
        self, data: _Trajectories, recon: torch.Tensor, behavior_log_std: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``l'`` (``[P, num_trajectories]``, differentiable), the reconstructions' means, log-stds.

        Every reconstruction scores every trajectory, but ``lambda_j =
        LSE_i l'_{i,j} - ...`` passes to ``l'_{i,j}`` the gradient weight
        ``softmax_i(l'_{i,j})``, which is exactly 0 in float64 for all but a few
        ``i`` once trajectories are long (likelihood gaps of hundreds of nats). So
        all pairs are scored without autograd first, and only the pairs with a
        non-zero weight are scored again with it: the value is the full pass's and
        the gradient that of the full computation (tested), at a fraction of its cost.
        """
        spec = self.policy_spec
        _check_memory(len(recon) * len(data.states) * max(spec.hidden), recon.device)
        with torch.no_grad():
            mean, log_std = PolicyPopulation(spec, recon).distribution_params(data.states)
            full = self._log_likelihoods(data, mean, self._kernel(log_std, behavior_log_std))
            weighted = (
                torch.softmax(full, dim=0) > 0
            )  # [P, num_trajectories]: the pairs that get a gradient
            if self.per_policy_weight > 0:  # and each policy's own trajectories
                weighted |= self._own_pairs(data)
        rows = []
        for i in range(len(recon)):
            steps = weighted[i][data.traj_ids]  # [S]: the steps of those trajectories
            subset = data._replace(
                states=data.states[steps],
                actions=data.actions[steps],
                traj_ids=data.traj_ids[steps],
            )
            sub_mean, sub_log_std = PolicyPopulation(spec, recon[i : i + 1]).distribution_params(
                subset.states
            )
            original = None if behavior_log_std is None else behavior_log_std[i : i + 1, steps]
            scored = self._log_likelihoods(subset, sub_mean, self._kernel(sub_log_std, original))
            # the value of the full pass (bit-equal to the originals' at an identity
            # reconstruction), the gradient of the pairs that carry one
            rows.append(
                torch.where(weighted[i], full[i] + (scored[0] - scored[0].detach()), full[i])
            )
        return torch.stack(rows), mean, log_std

    def behavior_log_prob(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``[P, num_trajectories]`` log-likelihoods ``l_{i,j}`` under the original policies.

        Args:
            tensordict: the input of :meth:`forward`.

        Returns:
            float64 ``[P, num_trajectories]``, trajectories ordered policy-major as in the input.
        """
        return self._behavior(self._trajectories(tensordict))[2]

    def prepare(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write what does not depend on the autoencoder into the batch, once per mini-batch.

        :meth:`neighbors` (per policy, padded: the ``neighbors`` key) and,
        unless ``action_std="original"`` (which needs the original stds at
        every step), :meth:`behavior_log_prob` (the ``behavior_log_prob``
        key): ``forward`` on this batch then reuses them (the ``I`` inner
        steps of Alg. 1). :class:`~torchrl_opc.trainers.CompressionTrainer`
        calls it at ``batch_process``.

        Args:
            tensordict: the input of :meth:`forward`.

        Returns:
            ``tensordict``, with the two entries set.
        """
        data = self._trajectories(tensordict)
        keys = self.tensor_keys
        neighbors = knn_indices(data.particles, self.k)
        policy = self._traj_policy(data)[data.particle_traj]
        tensordict.set(keys.neighbors, _per_policy(neighbors, policy, len(data.params)))
        if self.action_std != "original":
            tensordict.set(keys.behavior_log_prob, self._behavior(data)[2])
        return tensordict

    @staticmethod
    def _traj_policy(data: _Trajectories) -> torch.Tensor:
        """``[num_trajectories]``: the policy of each trajectory (policy-major)."""
        num_policies = data.params.shape[0]
        return torch.arange(data.num_traj, device=data.params.device) // (
            data.num_traj // num_policies
        )

    def _own_pairs(self, data: _Trajectories) -> torch.Tensor:
        """``[P, num_trajectories]`` bool: ``True`` where trajectory ``j`` is policy ``i``'s own."""
        num_policies = data.params.shape[0]
        own = self._traj_policy(data)
        return own == torch.arange(num_policies, device=own.device)[:, None]

    def per_policy_kl(
        self, log_prob_target: torch.Tensor, log_prob_behavior: torch.Tensor, data: _Trajectories
    ) -> torch.Tensor:
        """``[P]``: each policy's ``KL(p(tau | psi_i) || p(tau | psi_hat_i))``.

        Each reconstruction against its own original, on the original's own
        trajectories: for policy ``i``, the mean over its trajectories ``j`` of
        ``l_{i,j} - l'_{i,j}`` (the
        likelihoods of eq. 1's weights, tempered and strided alike), a
        Monte Carlo estimate of the KL between the trajectory distributions of
        each policy and its reconstruction. The dynamics cancel as in the
        weights; by the data-processing inequality it bounds the per-policy
        occupancy KL (times the horizon). With the fixed kernel and the
        mean-action trajectories of curation it is ``sum_t ||a_t -
        mean_hat_i(s_t)||^2 / (2 bandwidth^2)``: it grows with the drift of a
        reconstruction instead of vanishing like an importance weight.
        """
        own = self._own_pairs(data)
        gap = log_prob_behavior - log_prob_target  # [P, num_trajectories]
        return gap[own].reshape(len(own), -1).mean(-1)  # own trajectories are policy-major

    def _policy_weights(self, tensordict: TensorDictBase, num_policies: int) -> torch.Tensor | None:
        """The batch's ``priority_weight`` entry, checked (``None`` when absent or disabled)."""
        weights = self._maybe_get_priority_weight(tensordict)
        if weights is None:
            return None
        if (
            weights.shape != (num_policies,)
            or not weights.is_floating_point()
            or not bool(torch.isfinite(weights).all() and (weights > 0).all())
        ):
            raise ValueError(
                f"{self.tensor_keys.priority_weight!r} must hold {num_policies} finite positive "
                f"importance weights (one per policy), got {weights.dtype} {list(weights.shape)}."
            )
        return weights.to(torch.float64)

    def _prepared_neighbors(self, tensordict: TensorDictBase, data: _Trajectories) -> torch.Tensor:
        """The ``neighbors`` entry as ``[num_particles, k]``, or a fresh search without one."""
        key = self.tensor_keys.neighbors
        padded = tensordict.get(key, None)
        if padded is None:
            return knn_indices(data.particles, self.k)
        num_particles = len(data.particles)
        shaped = (
            padded.ndim == 3
            and padded.shape[0] == len(data.params)
            and padded.shape[-1] == self.k
            and padded.dtype == torch.int64
        )
        rows = padded.reshape(-1, self.k) if shaped else None
        valid = rows[:, 0] >= 0 if shaped else None
        if not shaped or int(valid.sum()) != num_particles:
            raise ValueError(
                f"{key!r} does not hold the {num_particles} particles' {self.k} neighbors of this "
                f"batch (got {padded.dtype} {list(padded.shape)}): it was prepared for another "
                "batch or other settings; call prepare(batch) again."
            )
        neighbors = rows[valid]
        if int(neighbors.min()) < 0 or int(neighbors.max()) >= num_particles:
            raise ValueError(f"{key!r} holds indices outside the batch's particles.")
        return neighbors

    def _prepared_behavior(
        self, tensordict: TensorDictBase, data: _Trajectories
    ) -> torch.Tensor | None:
        """The ``behavior_log_prob`` entry (``None`` if absent, or with ``"original"``)."""
        if self.action_std == "original":
            return None
        key = self.tensor_keys.behavior_log_prob
        value = tensordict.get(key, None)
        if value is not None and (
            value.shape != (len(data.params), data.num_traj) or value.dtype != torch.float64
        ):
            raise ValueError(
                f"{key!r} must be float64 [{len(data.params)}, {data.num_traj}] for this batch, "
                f"got {value.dtype} {list(value.shape)}: call prepare(batch) again."
            )
        return value

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute ``KL(d_psi || d_psi_hat)`` on the mini-batch.

        Args:
            tensordict: input with batch size ``[P]`` (or ``[]``) and the keys above.

        Returns:
            A ``TensorDict(batch_size=[])`` with the output entries above.

        Raises:
            KeyError: if a required key is missing.
            ValueError: if an entry has the wrong shape or dtype (the message names
                the key), or ``k`` exceeds the number of particles.
        """
        data = self._trajectories(tensordict)
        num_policies = data.params.shape[0]
        num_particles = len(data.particles)
        neighbors = self._prepared_neighbors(tensordict, data)
        log_prob_behavior = self._prepared_behavior(tensordict, data)
        behavior_log_std = None
        if log_prob_behavior is None or self.action_std == "original":
            _, behavior_log_std, log_prob_behavior = self._behavior(data)
        recon = _reconstruct(self.autoencoder, data.params)
        log_prob_target, mean, log_std = self._target(data, recon, behavior_log_std)
        log_weights = trajectory_log_weights(
            log_prob_target, log_prob_behavior
        )  # [num_trajectories]
        particle_traj = data.particle_traj
        traj_policy = self._traj_policy(data)
        particle_policy = traj_policy[particle_traj]
        particle_weights = _policy_particle_weights(particle_policy, num_policies)
        policy_weights = self._policy_weights(tensordict, num_policies)
        if policy_weights is not None:  # the importance-weighted mixture of the batch
            particle_weights = particle_weights * policy_weights[particle_policy]
        loss = knn_kl_divergence(
            None,
            log_weights[particle_traj],
            neighbors=neighbors,
            self_normalized=self.self_normalized,
            particle_weights=particle_weights,
        )
        each_policy = self.per_policy_kl(log_prob_target, log_prob_behavior, data)
        tensordict.set(self.tensor_keys.priority, each_policy.detach().clamp_min(0.0))
        per_policy = _reduce(each_policy, self.reduction, weights=policy_weights)
        with torch.no_grad():
            # each reconstruction on the valid steps of its own policy's trajectories
            own_match = (log_prob_target.detach().argmax(0) == traj_policy).double().mean()
            own = traj_policy[data.traj_ids]
            steps = torch.arange(len(own), device=own.device)
            own_error = mean[own, steps] - data.actions.to(mean.dtype)
            own_log_std = log_std[own, steps]
            spec = self.policy_spec
            margin = 0.01 * (spec.log_std_max - spec.log_std_min)
            at_bound = (own_log_std <= spec.log_std_min + margin) | (
                own_log_std >= spec.log_std_max - margin
            )
        return TensorDict(
            {
                "loss_occupancy_kl": loss.to(recon.dtype),
                "loss_per_policy_kl": (
                    self.per_policy_weight * per_policy
                    if self.per_policy_weight > 0
                    else per_policy.detach() * 0.0
                ).to(recon.dtype),
                "per_policy_kl": each_policy.detach().mean().to(recon.dtype),
                "effective_sample_size": effective_sample_size(log_weights.detach()).to(
                    recon.dtype
                ),
                "num_particles": torch.tensor(num_particles, device=recon.device),
                "mean_action_error": own_error.pow(2).mean().sqrt(),
                "log_std_at_bound": at_bound.to(recon.dtype).mean(),
                "own_match_fraction": own_match.to(recon.dtype),
            },
            batch_size=[],
        )


class ActionKLLoss(LossKeysMixin, LossModule):
    """APC's action-matching loss ``E_theta[KL(pi_theta || pi_g(f(theta)))]`` (Sec. 3 item 2).

    At each sampled state, the diagonal Gaussian action distribution of every
    original policy (detached, the target) is compared in closed form with that
    of its reconstruction ``autoencoder(theta)``, with
    :func:`torch.distributions.kl_divergence`; the loss averages over states and
    policies. It is the baseline OPC replaces with :class:`OccupancyKLLoss`.

    Args:
        autoencoder: the policy autoencoder ``g o f``; any ``nn.Module`` mapping
            ``[P, num_params]`` to ``[P, num_params]`` works.
        policy_spec: the architecture of the policies.

    Keyword Args:
        particle_stride: with the trajectory layout, compare at every
            ``particle_stride``-th valid step of each trajectory
            (``t = 0, s, 2s, ...``), as :class:`OccupancyKLLoss` keeps its
            particles; 1 (default) compares at every valid state.
        reduction: ``"mean"`` (default: the mean over policies and states),
            ``"sum"`` (the sum over policies of each one's mean over its
            states) or ``"none"`` (``[P]``, each policy's mean), as TorchRL's losses.

    Input keys (configurable with :meth:`set_keys`; input batch size ``[P]``):
        * ``params``: ``[P, num_params]`` flat parameters of the original policies.
        * ``observation``: ``[P, B, obs_dim]``, the ``B`` states at which policy
          ``i`` and its reconstruction are compared, or ``[B, obs_dim]`` states
          shared by all policies (then the input's batch size must be ``[]``,
          since a ``[B, obs_dim]`` entry does not fit a ``[P]`` batch), or the
          trajectory layout of :class:`OccupancyKLLoss`, ``[P, n, T, obs_dim]``
          with ``mask``: then every policy is compared at the valid states
          of the mini-batch, pooled (the states its trajectories visited),
          every ``particle_stride``-th step of each trajectory: the occupancy
          loss's particles, so both losses train on the same states.
        * ``mask``: ``[P, n, T]`` bool valid steps (TorchRL's
          ``("collector", "mask")``), read only with the trajectory layout.

    Output entries (``out_keys``):
        * ``loss_action_kl``: the differentiable KL, reduced by ``reduction``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.modules import PolicySpec
        >>> from torchrl_opc.modules.autoencoder import PolicyAutoencoder
        >>> from torchrl_opc.objectives import ActionKLLoss
        >>> _ = torch.manual_seed(0)
        >>> spec = PolicySpec(obs_low=(-1.0, -1.0), obs_high=(1.0, 1.0), action_dim=1, hidden=(4,))
        >>> td = TensorDict(
        ...     params=torch.randn(3, spec.num_params),
        ...     observation=torch.rand(3, 16, 2) * 2 - 1,
        ...     batch_size=[3],
        ... )
        >>> loss_fn = ActionKLLoss(PolicyAutoencoder(spec.num_params, latent_dim=2), spec)
        >>> loss_fn.in_keys, loss_fn.out_keys
        (['params', 'observation', ('collector', 'mask')], ['loss_action_kl'])
        >>> out = loss_fn(td)
        >>> out["loss_action_kl"].backward()
        >>> bool(out["loss_action_kl"] >= 0)
        True
        >>> loss = loss_fn(params=td["params"], observation=td["observation"])  # keyword tensors
        >>> torch.equal(loss, out["loss_action_kl"])
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            params: flat parameters of the original policies, ``[P, num_params]``.
            observation: comparison states, ``[P, B, obs_dim]``, ``[B, obs_dim]``
                or ``[P, n, T, obs_dim]`` trajectories.
            mask: valid steps ``[P, n, T]`` of the trajectory layout.
        """

        params: NestedKey = "params"
        observation: NestedKey = "observation"
        mask: NestedKey = MASK_KEY

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    DEFAULT_OUT_KEYS = ("loss_action_kl",)

    def __init__(
        self,
        autoencoder: PolicyAutoencoder | nn.Module,
        policy_spec: PolicySpec,
        *,
        particle_stride: int = 1,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        if not isinstance(autoencoder, nn.Module):
            raise TypeError(f"autoencoder must be an nn.Module, got {type(autoencoder).__name__}.")
        if not isinstance(policy_spec, PolicySpec):
            raise TypeError(f"policy_spec must be a PolicySpec, got {type(policy_spec).__name__}.")
        _check_sizes(autoencoder, policy_spec)
        self.autoencoder = autoencoder
        self.policy_spec = policy_spec
        self.particle_stride = check_positive_int("particle_stride", particle_stride)
        self.reduction = _check_reduction(reduction)

    @property
    def functional(self) -> bool:
        """``False``: the autoencoder is trained in place, a plain module (TorchRL's convention)."""
        return False

    def _input_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.params, keys.observation, keys.mask]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute the mean action KL on the mini-batch.

        Args:
            tensordict: input with batch size ``[P]`` (or ``[]``) and the keys above.

        Returns:
            A ``TensorDict(batch_size=[])`` with ``loss_action_kl``.

        Raises:
            KeyError: if a required key is missing.
            ValueError: if an entry has the wrong shape (the message names the key).
        """
        keys = self.tensor_keys
        spec = self.policy_spec
        params = _get(tensordict, keys.params, "params")
        _check_params(params, keys.params, spec)
        obs = _get(tensordict, keys.observation, "observation")
        if obs.ndim == 4 and obs.shape[0] == params.shape[0]:  # trajectory layout
            # [num_states, obs_dim]: the pooled valid states at the stride, shared by all
            mask = _get_mask(tensordict, keys.mask, obs.shape[:3])
            obs = obs[mask & _on_stride(mask, self.particle_stride)]
        shape_ok = obs.ndim == 2 or (obs.ndim == 3 and obs.shape[0] == params.shape[0])
        if not shape_ok or obs.shape[-1] != spec.obs_dim or obs.shape[-2] < 1:
            raise ValueError(
                f"{keys.observation!r} must have shape [P={params.shape[0]}, B, {spec.obs_dim}], "
                f"[B, {spec.obs_dim}] with B >= 1 or [P, n, T, {spec.obs_dim}] with valid "
                f"steps, got {list(obs.shape)}."
            )
        if not obs.is_floating_point():
            raise ValueError(f"{keys.observation!r} must be a float tensor, got {obs.dtype}.")
        _check_finite_steps(obs, keys.observation, None)  # the valid states only, if masked
        _check_memory(2 * params.shape[0] * obs.shape[-2] * max(spec.hidden), params.device)
        recon = _reconstruct(self.autoencoder, params)
        with torch.no_grad():
            original = PolicyPopulation(spec, params.detach()).distribution(obs)
        reconstructed = PolicyPopulation(spec, recon).distribution(obs)
        kl = kl_divergence(original, reconstructed)  # [P, B]
        # each policy's mean over its states, [P], reduced as TorchRL's losses reduce
        loss = _reduce(kl.mean(-1), self.reduction)
        return TensorDict({"loss_action_kl": loss}, batch_size=[])
