"""Persistent data: the trajectory store."""

from torchrl_opc.data.trajectory_store import TRAJECTORY_KEY, TrajectoryStore

__all__ = ["TRAJECTORY_KEY", "TrajectoryStore"]
