"""Persistent data: the trajectory store."""

from torchrl_opc.data.trajectory_store import MASK_KEY, TRAJECTORY_KEY, TrajectoryStore

__all__ = ["MASK_KEY", "TRAJECTORY_KEY", "TrajectoryStore"]
