"""Persistent data: the trajectory store."""

from torchrl_opc.data.trajectory_store import TrajectoryStore

__all__ = ["TrajectoryStore"]
