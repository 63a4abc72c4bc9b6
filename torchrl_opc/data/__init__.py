"""Persistent data: the trajectory store, and the policy dataset Alg. 1 trains on."""

from torchrl_opc.data.policy_dataset import (
    DistinctPrioritizedSampler,
    DistinctRandomSampler,
    policy_dataset,
)
from torchrl_opc.data.trajectory_store import MASK_KEY, TRAJECTORY_KEY, TrajectoryStore

__all__ = [
    "MASK_KEY",
    "TRAJECTORY_KEY",
    "DistinctPrioritizedSampler",
    "DistinctRandomSampler",
    "TrajectoryStore",
    "policy_dataset",
]
