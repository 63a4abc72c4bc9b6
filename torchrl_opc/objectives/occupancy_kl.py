"""TorchRL losses of latent behavior compression: OPC's occupancy KL and APC's action KL.

* :class:`OccupancyKLLoss`: OPC's ``L_B = KL(d_psi || d_psi_hat)`` between the state
  occupancies of a mini-batch of original policies ``psi`` and of their
  reconstructions ``psi_hat = g(f(psi))`` (Sec. 4 item 2, eq. 1, App. C, Alg. 1),
  estimated with the importance sampling k-NN estimator on the batch's trajectories;
* :class:`ActionKLLoss`: APC's baseline ``L_B = E_theta[KL(pi_theta || pi_g(f(theta)))]``
  (Sec. 3 item 2), the closed-form KL between the Gaussian action distributions
  of each original policy and its reconstruction at sampled states.

Both follow TorchRL's :class:`~torchrl.objectives.LossModule` conventions: the
input keys are configurable with :meth:`set_keys`, and ``forward`` returns a
``TensorDict`` whose ``loss_*`` entries are to be optimised (summed) and whose
other entries are detached diagnostics.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, is_non_tensor
from tensordict.utils import NestedKey
from torch import nn
from torch.distributions import kl_divergence
from torchrl.objectives import LossModule

from torchrl_opc._checks import check_positive_int
from torchrl_opc.modules.autoencoder import PolicyAutoencoder
from torchrl_opc.modules.policy import PolicyPopulation, PolicySpec
from torchrl_opc.objectives.functional import (
    effective_sample_size,
    knn_indices,
    knn_kl_divergence,
    trajectory_log_weights,
)

__all__ = ["ActionKLLoss", "OccupancyKLLoss"]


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


def _check_params(params: torch.Tensor, key: NestedKey, spec: PolicySpec) -> None:
    if params.ndim != 2 or params.shape[1] != spec.num_params or not params.is_floating_point():
        raise ValueError(
            f"{key!r} must be a float tensor [P, {spec.num_params}], "
            f"got {params.dtype} {list(params.shape)}."
        )
    if params.shape[0] < 1:
        raise ValueError(f"{key!r} must hold at least one policy, got {list(params.shape)}.")


def _reconstruct(autoencoder: nn.Module, params: torch.Tensor) -> torch.Tensor:
    recon = autoencoder(params)
    if recon.shape != params.shape:
        raise ValueError(
            f"the autoencoder must return a tensor of the shape of its input "
            f"{list(params.shape)}, got {list(recon.shape)}."
        )
    return recon


class OccupancyKLLoss(LossModule):
    """OPC's mixture-occupancy loss ``KL(d_psi || d_psi_hat)`` (Sec. 4 item 2, eq. 1, Alg. 1).

    For a mini-batch of ``P`` original policies ``psi`` with ``n`` trajectories
    each (``N = P * n`` trajectories in all), the reconstructions are
    ``psi_hat = autoencoder(psi)``. Every trajectory ``tau_j`` is scored by every
    policy: ``l_{i,j} = sum_t mask * log pi_{psi_i}(a_t | s_t)`` (original
    policies, no gradient) and ``l'_{i,j}`` the same under ``psi_hat_i`` (with
    gradient into the autoencoder), both ``[P, N]``. The trajectory log weights
    ``lambda = trajectory_log_weights(l', l)`` (App. C) are given to every valid
    state of their trajectory, and ``knn_kl_divergence`` over the valid states
    (the particles) gives the estimate of eq. 1. With a perfect reconstruction
    all weights are equal and the loss is exactly 0.

    The trajectories are collected with the deterministic (mean) actions of the
    original policies, but scored with the *stochastic* Gaussian likelihood of
    the policies (App. D, "Practical Implementation of Policy Stochasticity"):
    the variance heads act as a smoothing kernel so that every density ratio is
    finite, at the price of a bias in the importance sampling estimator.

    The neighbour search depends on the states only, not on the autoencoder, so
    in Alg. 1 it is done once per mini-batch and reused across the ``I`` inner
    gradient steps: :meth:`prepare` stores :meth:`neighbors` under the
    ``"knn_indices"`` key of the input as a non-tensor entry (its leading
    dimension is the number of valid states, not ``P``, so it cannot be an
    ordinary entry of a ``[P]`` tensordict); without that entry, ``forward``
    searches the neighbours itself on every call.

    Args:
        autoencoder: the policy autoencoder ``g o f``; any ``nn.Module`` mapping
            ``[P, num_params]`` to ``[P, num_params]`` works.
        policy_spec: the architecture of the policies.

    Keyword Args:
        k: neighbours per particle, itself included (the paper uses 30). Must
            not exceed the number of valid states of a batch.

    Input keys (configurable with :meth:`set_keys`; input batch size ``[P]``):
        * ``params``: ``[P, num_params]`` flat parameters of the original policies.
        * ``observation``: ``[P, n, T, obs_dim]`` states ``s_t`` of each policy's
          ``n`` trajectories (padded to ``T`` steps).
        * ``action``: ``[P, n, T, action_dim]`` actions ``a_t`` taken in them.
        * ``mask``: ``[P, n, T]`` bool, ``True`` on valid (non-padded) steps; the
          padded steps are never evaluated, so they may hold anything.
        * ``knn_indices`` (optional): ``[num_valid, k]`` int64 neighbour indices of
          the valid states, in the order of ``observation[mask]``, from
          :meth:`neighbors`, stored as a non-tensor entry (or as a plain entry
          of an input whose batch size is ``[]``).

    Output entries:
        * ``loss_occupancy_kl``: the differentiable estimate of eq. 1.
        * ``effective_sample_size``: ``1 / sum_j w_j^2`` of the ``N`` trajectory
          weights (detached).
        * ``num_particles``: the number of valid states (detached).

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
        ...     mask=torch.ones(P, n, T, dtype=torch.bool),
        ...     batch_size=[P],
        ... )
        >>> ae = PolicyAutoencoder(spec.num_params, latent_dim=2)
        >>> loss_fn = OccupancyKLLoss(ae, spec, k=5)
        >>> td = loss_fn.prepare(td)  # neighbours, once per mini-batch
        >>> for _ in range(2):  # the I inner steps of Alg. 1
        ...     out = loss_fn(td)
        ...     out["loss_occupancy_kl"].backward()
        >>> sorted(out.keys())
        ['effective_sample_size', 'loss_occupancy_kl', 'num_particles']
        >>> out["num_particles"].item()
        60
        >>> bool(torch.isfinite(out["loss_occupancy_kl"]))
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
            knn_indices: optional precomputed neighbours, ``[num_valid, k]`` int64.
        """

        params: NestedKey = "params"
        observation: NestedKey = "observation"
        action: NestedKey = "action"
        mask: NestedKey = "mask"
        knn_indices: NestedKey = "knn_indices"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        autoencoder: PolicyAutoencoder | nn.Module,
        policy_spec: PolicySpec,
        *,
        k: int = 30,
    ) -> None:
        super().__init__()
        if not isinstance(autoencoder, nn.Module):
            raise TypeError(f"autoencoder must be an nn.Module, got {type(autoencoder).__name__}.")
        if not isinstance(policy_spec, PolicySpec):
            raise TypeError(f"policy_spec must be a PolicySpec, got {type(policy_spec).__name__}.")
        self.autoencoder = autoencoder
        self.policy_spec = policy_spec
        self.k = check_positive_int("k", k)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _trajectories(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, int]:
        """Validated ``params``, valid states, valid actions, their trajectory ids, and ``N``."""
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
        traj_ids = torch.arange(num_traj, device=mask.device)[:, None].expand_as(flat_mask)
        traj_ids = traj_ids[flat_mask]
        states = obs.reshape(num_traj, -1, spec.obs_dim)[flat_mask]
        actions = action.reshape(num_traj, -1, spec.action_dim)[flat_mask]
        return params, states, actions, traj_ids, num_traj

    def neighbors(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The ``k`` nearest valid states of every valid state, for reuse across steps.

        Store the result under the ``knn_indices`` key of the input with
        ``td.set_non_tensor``: the states do not change across the ``I`` inner
        steps of Alg. 1, so neither do their neighbours.

        Args:
            tensordict: the input of :meth:`forward` (``knn_indices`` not needed).

        Returns:
            ``[num_valid, k]`` int64 indices into ``observation[mask]``.
        """
        _, states, _, _, _ = self._trajectories(tensordict)
        return knn_indices(states, self.k)

    def prepare(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Attach the neighbours of the batch's states, once per mini-batch (Alg. 1).

        :class:`~torchrl_opc.trainers.CompressionTrainer` calls this before the
        ``I`` inner steps of every mini-batch.

        Args:
            tensordict: the input of :meth:`forward`.

        Returns:
            The same tensordict, with :meth:`neighbors` under ``knn_indices``.
        """
        tensordict.set_non_tensor(self.tensor_keys.knn_indices, self.neighbors(tensordict))
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute ``KL(d_psi || d_psi_hat)`` on the mini-batch.

        Args:
            tensordict: input with batch size ``[P]`` and the keys above.

        Returns:
            A ``TensorDict(batch_size=[])`` with ``loss_occupancy_kl``,
            ``effective_sample_size`` and ``num_particles``.

        Raises:
            KeyError: if a required key is missing.
            ValueError: if an entry has the wrong shape or dtype (the message names
                the key), or ``k`` exceeds the number of valid states.
        """
        params, states, actions, traj_ids, num_traj = self._trajectories(tensordict)
        neighbors = tensordict.get(self.tensor_keys.knn_indices, None)
        if is_non_tensor(neighbors):
            neighbors = tensordict.get_non_tensor(self.tensor_keys.knn_indices)
        if neighbors is None:
            neighbors = knn_indices(states, self.k)
        elif (
            not isinstance(neighbors, torch.Tensor)
            or neighbors.ndim != 2
            or neighbors.shape != (states.shape[0], self.k)
            or neighbors.dtype != torch.int64
        ):
            raise ValueError(
                f"{self.tensor_keys.knn_indices!r} must be an int64 tensor "
                f"[{states.shape[0]}, {self.k}] (num_valid, k), "
                f"got {getattr(neighbors, 'dtype', type(neighbors))} "
                f"{list(getattr(neighbors, 'shape', []))}."
            )
        recon = _reconstruct(self.autoencoder, params)
        num_policies = params.shape[0]

        def trajectory_log_likelihoods(policy_params: torch.Tensor) -> torch.Tensor:
            step = PolicyPopulation(self.policy_spec, policy_params).log_prob(states, actions)
            out = step.new_zeros(num_policies, num_traj)
            return out.index_add(1, traj_ids, step)  # [P, N]: sum over each trajectory's steps

        with torch.no_grad():
            log_prob_behavior = trajectory_log_likelihoods(params.detach())
        log_prob_target = trajectory_log_likelihoods(recon).to(log_prob_behavior.dtype)
        log_weights = trajectory_log_weights(log_prob_target, log_prob_behavior)  # [N]
        loss = knn_kl_divergence(None, log_weights[traj_ids], neighbors=neighbors)
        return TensorDict(
            {
                "loss_occupancy_kl": loss,
                "effective_sample_size": effective_sample_size(log_weights.detach()),
                "num_particles": torch.tensor(states.shape[0]),
            },
            batch_size=[],
        )


class ActionKLLoss(LossModule):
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

    Input keys (configurable with :meth:`set_keys`; input batch size ``[P]``):
        * ``params``: ``[P, num_params]`` flat parameters of the original policies.
        * ``observation``: ``[P, B, obs_dim]``, the ``B`` states at which policy
          ``i`` and its reconstruction are compared, or ``[B, obs_dim]`` states
          shared by all policies (then the input's batch size must be ``[]``,
          since a ``[B, obs_dim]`` entry does not fit a ``[P]`` batch), or the
          trajectory layout of :class:`OccupancyKLLoss`, ``[P, n, T, obs_dim]``
          with ``mask``: then every policy is compared at all the valid states
          of the mini-batch, pooled (the states its trajectories visited), so
          both losses train on the same data.
        * ``mask``: ``[P, n, T]`` bool valid steps, read only with the
          trajectory layout.

    Output entries:
        * ``loss_action_kl``: the differentiable mean KL.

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
        >>> out = loss_fn(td)
        >>> out["loss_action_kl"].backward()
        >>> bool(out["loss_action_kl"] >= 0)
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
        mask: NestedKey = "mask"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, autoencoder: PolicyAutoencoder | nn.Module, policy_spec: PolicySpec) -> None:
        super().__init__()
        if not isinstance(autoencoder, nn.Module):
            raise TypeError(f"autoencoder must be an nn.Module, got {type(autoencoder).__name__}.")
        if not isinstance(policy_spec, PolicySpec):
            raise TypeError(f"policy_spec must be a PolicySpec, got {type(policy_spec).__name__}.")
        self.autoencoder = autoencoder
        self.policy_spec = policy_spec

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute the mean action KL on the mini-batch.

        Args:
            tensordict: input with batch size ``[P]`` and the keys above.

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
            # [num_valid, obs_dim]: the pooled valid states, shared by all policies
            obs = obs[_get_mask(tensordict, keys.mask, obs.shape[:3])]
        shape_ok = obs.ndim == 2 or (obs.ndim == 3 and obs.shape[0] == params.shape[0])
        if not shape_ok or obs.shape[-1] != spec.obs_dim or obs.shape[-2] < 1:
            raise ValueError(
                f"{keys.observation!r} must have shape [P={params.shape[0]}, B, {spec.obs_dim}], "
                f"[B, {spec.obs_dim}] with B >= 1 or [P, n, T, {spec.obs_dim}] with valid "
                f"steps, got {list(obs.shape)}."
            )
        if not obs.is_floating_point():
            raise ValueError(f"{keys.observation!r} must be a float tensor, got {obs.dtype}.")
        recon = _reconstruct(self.autoencoder, params)
        with torch.no_grad():
            original = PolicyPopulation(spec, params.detach()).distribution(obs)
        reconstructed = PolicyPopulation(spec, recon).distribution(obs)
        loss = kl_divergence(original, reconstructed).mean()  # [P, B] -> scalar
        return TensorDict({"loss_action_kl": loss}, batch_size=[])
