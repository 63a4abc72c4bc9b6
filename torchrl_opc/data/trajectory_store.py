"""A directory of trajectories: a TorchRL replay buffer on memory-mapped storage.

One item per trajectory, ``[T]``-padded, ordered policy-major: item
``policy_id * trajectories_per_policy + trajectory_id``. Every item holds the
env's per-step keys (``"observation"``, ``"action"``, ``("next", ...)``), a
boolean ``"mask"`` of valid steps and the int32 ids ``"policy_id"`` and
``"trajectory_id"`` (per step, as TorchRL stores trajectory ids).

Layout of the directory::

    store/
        meta.json      what was collected, and which chunks are complete (atomic)
        storage/       the LazyMemmapStorage files (written in place)
        ...            the replay buffer's own dump (``rb.dumps``)
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from torchrl_opc.envs import task_reward

__all__ = ["TrajectoryStore"]

META_FILE = "meta.json"


def write_json_atomic(path: Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` to ``path`` through a temporary file and ``os.replace``."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as file:
        json.dump(payload, file, indent=1, sort_keys=True)
        file.flush()
        os.fsync(file.fileno())
    os.replace(tmp, path)


class TrajectoryStore:
    """Trajectories of a policy population, persisted in a directory.

    Built by :class:`~torchrl_opc.collectors.PolicyPopulationCollector`; open an
    existing one with :meth:`load`. :attr:`buffer` is a plain TorchRL
    ``TensorDictReplayBuffer`` (sample trajectories from it as usual).

    Args:
        path: the store's directory.
        meta: what was collected (env, task, counts, seed, ...).
        batch_size: default sample size of :attr:`buffer` (``None``: pass it to ``sample``).

    Examples:
        >>> import tempfile, torch
        >>> from torchrl_opc.collectors import PolicyPopulationCollector
        >>> from torchrl_opc.modules import PolicyPopulation, PolicySpec
        >>> pop = PolicyPopulation.uniform(
        ...     PolicySpec.for_env("mountain_car"), 3, generator=torch.Generator().manual_seed(0)
        ... )
        >>> path = tempfile.mkdtemp()
        >>> store = PolicyPopulationCollector(
        ...     "mountain_car", pop, trajectories_per_policy=2, storage_dir=path, progress=False
        ... ).collect()
        >>> store.trajectories().batch_size
        torch.Size([3, 2, 999])
        >>> store.episode_returns("speed").shape
        torch.Size([3, 2])
        >>> TrajectoryStore.load(path).meta["num_policies"]
        3
    """

    def __init__(
        self, path: str | os.PathLike, meta: dict[str, Any], batch_size: int | None = None
    ):
        self.path = Path(path)
        self.meta = meta
        capacity = meta["num_policies"] * meta["trajectories_per_policy"]
        storage = LazyMemmapStorage(capacity, scratch_dir=self.path / "storage")
        self.buffer = TensorDictReplayBuffer(storage=storage, batch_size=batch_size)

    @classmethod
    def load(cls, path: str | os.PathLike, batch_size: int | None = None) -> TrajectoryStore:
        """Open the store in ``path`` (memory-mapped: nothing is read into RAM)."""
        path = Path(path)
        if not (path / META_FILE).is_file():
            raise ValueError(f"{str(path)!r} is not a trajectory store: it has no {META_FILE}.")
        with open(path / META_FILE) as file:
            meta = json.load(file)
        store = cls(path, meta, batch_size=batch_size)
        if meta["completed_chunks"]:
            store.buffer.loads(path)
        return store

    @property
    def complete(self) -> bool:
        """Whether every chunk of the collection has been written."""
        return len(self.meta["completed_chunks"]) == self.meta["num_chunks"]

    def write_chunk(self, chunk: int, start: int, trajectories: TensorDictBase) -> None:
        """Write ``trajectories`` at items ``start, ...`` and commit ``chunk`` (atomically).

        Items are written by index, so rewriting a chunk after an interruption
        replaces it: no duplicate, no gap.
        """
        index = torch.arange(start, start + trajectories.shape[0])
        self.buffer.storage.set(index, trajectories)
        self.buffer.dumps(self.path)
        self.meta["completed_chunks"] = sorted({*self.meta["completed_chunks"], chunk})
        self.save_meta()

    def save_meta(self) -> None:
        """Write :attr:`meta` atomically."""
        self.path.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.path / META_FILE, self.meta)

    def __len__(self) -> int:
        return len(self.buffer)

    def trajectories(self) -> TensorDictBase:
        """All trajectories, a memory-mapped ``[num_policies, trajectories_per_policy, T]`` view."""
        if not self.complete:
            raise RuntimeError(
                f"the store in {str(self.path)!r} is incomplete "
                f"({len(self.meta['completed_chunks'])}/{self.meta['num_chunks']} chunks): "
                "rerun its collector with the same arguments to finish it."
            )
        data = self.buffer.storage.get(slice(None))
        return data.view(self.meta["num_policies"], self.meta["trajectories_per_policy"], -1)

    def episode_returns(self, task: str) -> torch.Tensor:
        """Undiscounted return of every stored trajectory on ``task``, ``[M, n]``.

        Exact when the store was collected with ``downsample=1``; with a stride
        ``k`` it sums the rewards of the kept steps only.
        """
        data = self.trajectories()
        rewards = task_reward(self.meta["env_name"], task, data).squeeze(-1)
        return (rewards * data["mask"]).sum(-1)
