"""A directory of trajectories: a TorchRL replay buffer on memory-mapped files.

One item per trajectory, ``[T]``-padded, ordered policy-major: item
``policy_id * trajectories_per_policy + trajectory_id``. Every item holds the
env's per-step keys (``"observation"``, ``"action"``, ``("next", ...)``), a
boolean ``"mask"`` of valid steps and the int32 ids ``"policy_id"`` and
``"trajectory_id"`` (per step, as TorchRL stores trajectory ids).

Layout of the directory::

    store/
        meta.json      what was collected, the layout of the files, and each
                       complete chunk with the SHA-256 of its bytes (atomic)
        storage/       one raw C-order memmap file per key, ``[capacity, T, ...]``
                       (``observation.memmap``, ``next/observation.memmap``, ...)
        .lock          held by the collector writing the store

Nothing in the directory is ever unpickled: the store reopens its files from
the JSON layout. Opening checks every file's size; :meth:`TrajectoryStore.verify`
(or ``load(..., verify=True)``) also checks every complete chunk's checksums.
Loading never writes: the files are mapped copy-on-write.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage

from torchrl_opc._io import DirectoryLock, read_json, sha256_bytes, write_json_atomic
from torchrl_opc.envs import task_reward

__all__ = ["TrajectoryStore"]

META_FILE = "meta.json"
STORAGE_DIR = "storage"
LOCK_FILE = ".lock"
FORMAT = "torchrl_opc.TrajectoryStore"
FORMAT_VERSION = 2

_DTYPES = {
    "bool": torch.bool,
    "uint8": torch.uint8,
    "int8": torch.int8,
    "int16": torch.int16,
    "int32": torch.int32,
    "int64": torch.int64,
    "float16": torch.float16,
    "float32": torch.float32,
    "float64": torch.float64,
}
_DTYPE_NAMES = {dtype: name for name, dtype in _DTYPES.items()}
_KEY_PART = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_\-]*")
_HASH_BLOCK = 1 << 22


def _file_of(key: list[str]) -> str:
    """The storage file of a (nested) key, relative to ``storage/``."""
    return "/".join(key) + ".memmap"


def _layout_of(trajectories: TensorDictBase) -> dict[str, Any]:
    """The JSON layout of a chunk: per-item batch shape, and each leaf's shape and dtype."""
    entries = []
    for key in sorted(
        trajectories.keys(include_nested=True, leaves_only=True),
        key=lambda k: (k,) if isinstance(k, str) else k,
    ):
        key = [key] if isinstance(key, str) else list(key)
        if not all(_KEY_PART.fullmatch(part) for part in key):
            raise ValueError(f"trajectory key {key} cannot name a storage file.")
        value = trajectories.get(tuple(key))
        if value.dtype not in _DTYPE_NAMES:
            raise ValueError(f"trajectory key {key} has unsupported dtype {value.dtype}.")
        entries.append(
            {"key": key, "shape": list(value.shape[1:]), "dtype": _DTYPE_NAMES[value.dtype]}
        )
    return {"batch_shape": list(trajectories.batch_size[1:]), "keys": entries}


class TrajectoryStore:
    """Trajectories of a policy population, persisted in a directory.

    Built by :class:`~torchrl_opc.collectors.PolicyPopulationCollector`; open an
    existing one with :meth:`load`. :attr:`buffer` is a plain TorchRL
    ``TensorDictReplayBuffer`` over the complete chunks (sample trajectories
    from it as usual).

    Args:
        path: the store's directory.
        meta: what was collected (env, task, counts, seed, ...) and, for an
            existing store, its layout and complete chunks (as :meth:`load` reads them).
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
        >>> TrajectoryStore.load(path, verify=True).meta["num_policies"]
        3
    """

    def __init__(
        self, path: str | os.PathLike, meta: dict[str, Any], batch_size: int | None = None
    ):
        self.path = Path(path)
        meta.setdefault("format", FORMAT)
        meta.setdefault("format_version", FORMAT_VERSION)
        meta.setdefault("completed_chunks", [])
        meta.setdefault("chunks", {})
        meta.setdefault("storage", None)
        self.meta = meta
        self.batch_size = batch_size
        self.capacity = meta["num_policies"] * meta["trajectories_per_policy"]
        self._arrays: dict[str, np.memmap] = {}
        self._writable = False
        self._data: TensorDict | None = None
        self.buffer = TensorDictReplayBuffer(
            storage=TensorStorage(None, max_size=self.capacity), batch_size=batch_size
        )
        if meta["completed_chunks"]:
            self._check_sizes()
            self._open(writable=False)

    # ------------------------------------------------------------------ reading

    @classmethod
    def load(
        cls, path: str | os.PathLike, batch_size: int | None = None, *, verify: bool = False
    ) -> TrajectoryStore:
        """Open the store in ``path`` (memory-mapped: nothing is read into RAM).

        Reads JSON and raw tensor files only; writes nothing. Every file's size
        is checked against the layout in ``meta.json``.

        Args:
            path: the store's directory.
            batch_size: default sample size of :attr:`buffer`.
            verify: also check the SHA-256 of every complete chunk (reads all the data).

        Raises:
            ValueError: if ``path`` is not a trajectory store, or it is damaged
                (the message names the file and what to do).
        """
        path = Path(path)
        if path.exists() and not path.is_dir():
            raise ValueError(f"{str(path)!r} is a file, not a trajectory store directory.")
        meta_file = path / META_FILE
        if not meta_file.is_file():
            raise ValueError(f"{str(path)!r} is not a trajectory store: it has no {META_FILE}.")
        meta = read_json(meta_file, "trajectory store's metadata")
        cls._check_meta(meta_file, meta)
        store = cls(path, meta, batch_size=batch_size)
        if verify:
            store.verify()
        return store

    @staticmethod
    def _check_meta(meta_file: Path, meta: Any) -> None:
        """Refuse a ``meta.json`` that is not a well-formed store description."""

        def damaged(problem: str) -> ValueError:
            return ValueError(
                f"{str(meta_file)!r} {problem}: the trajectory store in "
                f"{str(meta_file.parent)!r} is damaged; delete that directory and rerun "
                "its collector."
            )

        if not isinstance(meta, dict):
            raise damaged(f"holds a {type(meta).__name__}, expected a JSON object")
        if meta.get("format") != FORMAT:
            if "format" not in meta and "completed_chunks" in meta:
                raise ValueError(
                    f"{str(meta_file.parent)!r} is a trajectory store of an older "
                    "torchrl_opc (a pickled TorchRL buffer dump), which this version does not "
                    "read because loading it could run code: delete the directory and rerun "
                    "its collector."
                )
            raise ValueError(
                f"{str(meta_file.parent)!r} is not a trajectory store: {META_FILE} has "
                f"format {meta.get('format')!r}, expected {FORMAT!r}."
            )
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{str(meta_file)!r} has format_version {meta.get('format_version')!r}; this "
                f"torchrl_opc reads version {FORMAT_VERSION}: use the torchrl_opc that wrote it."
            )
        for name in ("num_policies", "trajectories_per_policy", "num_chunks"):
            value = meta.get(name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise damaged(f"has {name}={value!r}, expected a positive int")
        capacity = meta["num_policies"] * meta["trajectories_per_policy"]
        completed = meta.get("completed_chunks")
        if (
            not isinstance(completed, list)
            or any(isinstance(c, bool) or not isinstance(c, int) for c in completed)
            or len(set(completed)) != len(completed)
            or any(not 0 <= c < meta["num_chunks"] for c in completed)
        ):
            raise damaged(
                f"has completed_chunks={completed!r}, expected distinct chunk indices in "
                f"[0, {meta['num_chunks']})"
            )
        chunks = meta.get("chunks")
        if not isinstance(chunks, dict):
            raise damaged(f"has chunks={chunks!r}, expected a JSON object")
        storage = meta.get("storage")
        if storage is None:
            if completed:
                raise damaged("lists complete chunks but no storage layout")
            return
        if (
            not isinstance(storage, dict)
            or storage.get("capacity") != capacity
            or not isinstance(storage.get("batch_shape"), list)
            or not isinstance(storage.get("keys"), list)
            or not storage["keys"]
        ):
            raise damaged(f"has a malformed storage layout {storage!r}")
        files = set()
        for entry in storage["keys"]:
            if (
                not isinstance(entry, dict)
                or not isinstance(entry.get("key"), list)
                or not entry["key"]
                or not all(
                    isinstance(part, str) and _KEY_PART.fullmatch(part) for part in entry["key"]
                )
                or entry.get("dtype") not in _DTYPES
                or not isinstance(entry.get("shape"), list)
                or any(
                    isinstance(n, bool) or not isinstance(n, int) or n < 0 for n in entry["shape"]
                )
            ):
                raise damaged(f"has a malformed storage entry {entry!r}")
            files.add(_file_of(entry["key"]))
        for chunk in completed:
            record = chunks.get(str(chunk))
            if (
                not isinstance(record, dict)
                or not isinstance(record.get("start"), int)
                or not isinstance(record.get("stop"), int)
                or not 0 <= record["start"] < record["stop"] <= capacity
                or not isinstance(record.get("sha256"), dict)
                or set(record["sha256"]) != files
            ):
                raise damaged(f"has no valid record of complete chunk {chunk}")

    def _entries(self) -> list[tuple[list[str], Path, torch.dtype, tuple[int, ...]]]:
        """``(key, file, dtype, full shape)`` of every stored key."""
        storage = self.meta["storage"]
        return [
            (
                entry["key"],
                self.path / STORAGE_DIR / _file_of(entry["key"]),
                _DTYPES[entry["dtype"]],
                (self.capacity, *entry["shape"]),
            )
            for entry in storage["keys"]
        ]

    @staticmethod
    def _nbytes(dtype: torch.dtype, shape: tuple[int, ...]) -> int:
        return math.prod(shape) * torch.empty((), dtype=dtype).element_size()

    def _check_sizes(self) -> None:
        """Refuse missing files, and files whose size is not the layout's."""
        for _, file, dtype, shape in self._entries():
            expected = self._nbytes(dtype, shape)
            if not file.is_file():
                raise ValueError(
                    f"{str(file)!r} is missing: the trajectory store in {str(self.path)!r} is "
                    "damaged; delete that directory and rerun its collector."
                )
            size = file.stat().st_size
            if size != expected:
                raise ValueError(
                    f"{str(file)!r} has {size} bytes, expected {expected} (shape {list(shape)}, "
                    f"{dtype}): the trajectory store in {str(self.path)!r} is damaged "
                    "(truncated or overwritten); delete that directory and rerun its collector."
                )

    def _open(self, *, writable: bool) -> None:
        """Map the storage files (copy-on-write for reading, shared for writing)."""
        arrays, tensors = {}, {}
        for key, file, dtype, shape in self._entries():
            np_dtype = torch.empty((), dtype=dtype).numpy().dtype
            array = np.memmap(file, dtype=np_dtype, mode="r+" if writable else "c", shape=shape)
            arrays[_file_of(key)] = array
            tensors[tuple(key)] = torch.from_numpy(array)
        batch = [self.capacity, *self.meta["storage"]["batch_shape"]]
        data = TensorDict(batch_size=batch)
        for key, tensor in tensors.items():
            data.set(key, tensor)
        self._arrays, self._data, self._writable = arrays, data, writable
        self._refresh_buffer()

    def _refresh_buffer(self) -> None:
        """Point :attr:`buffer` at the complete items (a prefix of the chunks)."""
        done, stop = set(self.meta["completed_chunks"]), 0
        chunk = 0
        while chunk in done:
            stop = self.meta["chunks"][str(chunk)]["stop"]
            chunk += 1
        storage = (
            TensorStorage(self._data[:stop])
            if stop and self._data is not None
            else TensorStorage(None, max_size=self.capacity)
        )
        self.buffer = TensorDictReplayBuffer(storage=storage, batch_size=self.batch_size)

    def verify(self) -> None:
        """Check the SHA-256 of every complete chunk of every file (reads all the data).

        Raises:
            ValueError: naming the first file and chunk whose bytes differ from
                what was written.
        """
        if not self.meta["completed_chunks"]:
            return
        self._check_sizes()
        for key, file, dtype, shape in self._entries():
            row = self._nbytes(dtype, shape[1:])
            with open(file, "rb") as handle:
                for chunk in sorted(self.meta["completed_chunks"]):
                    record = self.meta["chunks"][str(chunk)]
                    handle.seek(record["start"] * row)
                    hasher, left = hashlib.sha256(), (record["stop"] - record["start"]) * row
                    while left and (block := handle.read(min(left, _HASH_BLOCK))):
                        hasher.update(block)
                        left -= len(block)
                    if hasher.hexdigest() != record["sha256"][_file_of(key)]:
                        raise ValueError(
                            f"{str(file)!r} does not hold what chunk {chunk} wrote (SHA-256 "
                            f"mismatch): the trajectory store in {str(self.path)!r} is damaged; "
                            "delete that directory and rerun its collector."
                        )

    @property
    def complete(self) -> bool:
        """Whether every chunk of the collection has been written."""
        return len(self.meta["completed_chunks"]) == self.meta["num_chunks"]

    # ------------------------------------------------------------------ writing

    def writer_lock(self) -> DirectoryLock:
        """The advisory lock a writer holds on the store's directory (created if needed).

        See :class:`torchrl_opc._io.DirectoryLock`.
        """
        self.path.mkdir(parents=True, exist_ok=True)
        return DirectoryLock(self.path, "a collector is writing the trajectory store", LOCK_FILE)

    def _create_storage(self, layout: dict[str, Any]) -> None:
        """(Re)create the storage files, zero-filled, for a store with no complete chunk.

        The layout is committed to ``meta.json`` first, so the files it names are
        known to be the store's own: a later run that finds no complete chunk
        rewrites them (stale files of an interrupted first chunk included).
        """
        old = self.meta["storage"]
        self._arrays, self._data = {}, None
        self.meta["storage"] = {"capacity": self.capacity, **layout}
        self.meta["chunks"] = {}
        self.save_meta()
        if old is not None:
            kept = {_file_of(entry["key"]) for entry in layout["keys"]}
            for entry in old.get("keys", []):
                name = _file_of(entry["key"])
                if name not in kept:
                    (self.path / STORAGE_DIR / name).unlink(missing_ok=True)
        for _, file, dtype, shape in self._entries():
            file.parent.mkdir(parents=True, exist_ok=True)
            with open(file, "wb") as handle:  # truncates stale content
                handle.truncate(self._nbytes(dtype, shape))
        self._open(writable=True)

    def write_chunk(self, chunk: int, start: int, trajectories: TensorDictBase) -> None:
        """Write ``trajectories`` at items ``start, ...`` and commit ``chunk`` (atomically).

        Items are written by index, so rewriting a chunk after an interruption
        replaces it: no duplicate, no gap. The data is flushed to disk before
        ``meta.json`` records the chunk with the SHA-256 of its bytes.

        Raises:
            ValueError: if the items fall outside the store, or their keys,
                shapes or dtypes differ from the chunks already stored.
        """
        stop = start + trajectories.shape[0]
        if not 0 <= start < stop <= self.capacity:
            raise ValueError(
                f"items [{start}, {stop}) of chunk {chunk} fall outside the store's "
                f"{self.capacity} items."
            )
        layout = _layout_of(trajectories)
        if not self.meta["completed_chunks"]:
            self._create_storage(layout)
        else:
            stored = {k: v for k, v in self.meta["storage"].items() if k != "capacity"}
            if layout != stored:
                raise ValueError(
                    f"chunk {chunk} has layout {layout}, but the store in {str(self.path)!r} "
                    f"holds {stored}."
                )
            if not self._writable:
                self._open(writable=True)
        digests = {}
        for key, _, _, _ in self._entries():
            array = self._arrays[_file_of(key)]
            array[start:stop] = trajectories.get(tuple(key)).detach().cpu().numpy()
            array.flush()
            digests[_file_of(key)] = sha256_bytes(memoryview(array[start:stop]).cast("B"))
        self.meta["chunks"][str(chunk)] = {"start": start, "stop": stop, "sha256": digests}
        self.meta["completed_chunks"] = sorted({*self.meta["completed_chunks"], chunk})
        self.save_meta()
        self._refresh_buffer()

    def save_meta(self) -> None:
        """Write :attr:`meta` atomically."""
        self.path.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.path / META_FILE, self.meta)

    # ------------------------------------------------------------------ views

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
