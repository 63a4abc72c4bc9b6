"""Policy dataset curation (Sec. 4 item 1, App. B): OPC uniqueness, APC novelty, top-k.

* :func:`occupancy_uniqueness`: the OPC score ``rho = H(d_i) + KL(d_i || d_Psi)``
  (eq. 5) from per-policy Gaussian mixtures (:func:`fit_gmms`, App. B.2) and a
  reference mixture (App. B.3);
* :func:`action_novelty`: the APC baseline, mean distance to the ``k_n`` nearest
  policies in action space (eq. 2);
* :func:`select_top`: the curated dataset, the top 5 % by default, persisted as a
  :class:`CuratedDataset`.
"""

from torchrl_opc.curation.dataset import CuratedDataset
from torchrl_opc.curation.gmm import fit_gmms, gmm_log_prob, gmm_sample
from torchrl_opc.curation.novelty import (
    DEFAULT_NUM_NEIGHBORS,
    action_novelty,
    knn_novelty,
    sample_states,
)
from torchrl_opc.curation.selection import select_top
from torchrl_opc.curation.uniqueness import (
    DEFAULT_REFERENCE_SIZE,
    occupancy_uniqueness,
    uniqueness_from_gmms,
)

__all__ = [
    "CuratedDataset",
    "DEFAULT_NUM_NEIGHBORS",
    "DEFAULT_REFERENCE_SIZE",
    "action_novelty",
    "fit_gmms",
    "gmm_log_prob",
    "gmm_sample",
    "knn_novelty",
    "occupancy_uniqueness",
    "sample_states",
    "select_top",
    "uniqueness_from_gmms",
]
