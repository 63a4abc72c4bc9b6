"""Objectives of latent behavior compression (Sec. 4 item 2): the eq. 1 k-NN KL estimator.

* :func:`trajectory_log_weights`: log importance weights of trajectories (App. C);
* :func:`gaussian_log_likelihood`: the per-step Gaussian log-likelihood (App. C);
* :func:`knn_indices`: each particle's ``k`` nearest particles, itself included;
* :func:`knn_kl_divergence`: the importance sampling k-NN estimator (eq. 1);
* :func:`effective_sample_size`: ``1 / sum w^2``, a diagnostic of the weights;
* :func:`two_sample_knn_kl_divergence`: ``KL(p || q)`` from samples of both (the yardstick);
* :class:`OccupancyKLLoss`: OPC's TorchRL loss ``KL(d_psi || d_psi_hat)`` (eq. 1, Alg. 1);
* :class:`ActionKLLoss`: APC's baseline loss ``E[KL(pi_theta || pi_theta_hat)]``;
* :class:`PGPELoss`: the PGPE update (eq. 4) as a surrogate loss, and
  :func:`episode_returns`, the returns it reads from a generation's batch.
"""

from torchrl_opc.objectives.functional import (
    effective_sample_size,
    gaussian_log_likelihood,
    knn_indices,
    knn_kl_divergence,
    trajectory_log_weights,
    two_sample_knn_kl_divergence,
)
from torchrl_opc.objectives.occupancy_kl import (
    ACTION_STD_CHOICES,
    DEFAULT_BANDWIDTH,
    ActionKLLoss,
    OccupancyKLLoss,
)
from torchrl_opc.objectives.pgpe import PGPELoss, episode_returns

__all__ = [
    "ACTION_STD_CHOICES",
    "DEFAULT_BANDWIDTH",
    "ActionKLLoss",
    "OccupancyKLLoss",
    "PGPELoss",
    "effective_sample_size",
    "episode_returns",
    "gaussian_log_likelihood",
    "knn_indices",
    "knn_kl_divergence",
    "trajectory_log_weights",
    "two_sample_knn_kl_divergence",
]
