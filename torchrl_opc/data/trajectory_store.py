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
Loading never writes, and neither does reading a store being written: readers
(:attr:`TrajectoryStore.buffer`, :meth:`TrajectoryStore.trajectories`) see the
files mapped copy-on-write, so an in-place edit of what they return changes
memory only; only the writer's own internal mapping writes the files.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage

from torchrl_opc._checks import check_positive_int
from torchrl_opc._io import (
    DirectoryLock,
    check_format_version,
    damaged_error,
    read_json,
    sha256_bytes,
    sha256_file,
    write_json_atomic,
)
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
_REMEDY = "delete that directory and rerun its collector"


def _is_int(value: object, minimum: int = 0) -> bool:
    """Whether ``value`` is an ``int >= minimum`` (bools are not)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= minimum


def _damaged(file: Path, store: Path, problem: str) -> ValueError:
    """The error of a damaged file ``file`` of the store in ``store``."""
    return damaged_error(file, problem, f"the trajectory store in {str(store)!r}", _REMEDY)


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
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "completed_chunks": [],
            "chunks": {},
            "storage": None,
            **meta,
        }  # a copy: the caller's dict is left as it was
        self.meta = meta
        self.batch_size = batch_size
        self.capacity = meta["num_policies"] * meta["trajectories_per_policy"]
        self._arrays: dict[str, np.memmap] = {}  # the writer's own (shared) mappings
        self._writable = False
        self._data: TensorDict | None = None  # the readers' copy-on-write mappings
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
            return _damaged(meta_file, meta_file.parent, problem)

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
        check_format_version(meta_file, meta.get("format_version"), FORMAT_VERSION)
        for name in ("num_policies", "trajectories_per_policy", "policies_per_chunk", "num_chunks"):
            try:
                check_positive_int(name, meta.get(name))
            except ValueError as error:
                raise damaged(f"is malformed ({error})") from None
        if meta["num_chunks"] != math.ceil(meta["num_policies"] / meta["policies_per_chunk"]):
            raise damaged(
                f"has num_chunks={meta['num_chunks']}, but {meta['num_policies']} policies in "
                f"chunks of {meta['policies_per_chunk']} make "
                f"{math.ceil(meta['num_policies'] / meta['policies_per_chunk'])}"
            )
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
            or not all(_is_int(n) for n in storage["batch_shape"])
            or not isinstance(storage.get("keys"), list)
            or not storage["keys"]
        ):
            raise damaged(f"has a malformed storage layout {storage!r}")
        batch_shape = storage["batch_shape"]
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
                or not all(_is_int(n) for n in entry["shape"])
            ):
                raise damaged(f"has a malformed storage entry {entry!r}")
            if entry["shape"][: len(batch_shape)] != batch_shape:
                raise damaged(
                    f"has a storage entry {entry['key']} of shape {entry['shape']}, which does "
                    f"not start with the batch shape {batch_shape}"
                )
            files.add(_file_of(entry["key"]))
        for chunk in completed:
            record = chunks.get(str(chunk))
            start, stop = TrajectoryStore._chunk_items(meta, chunk)
            if (
                not isinstance(record, dict)
                or not _is_int(record.get("start"))
                or not _is_int(record.get("stop"))
                or (record["start"], record["stop"]) != (start, stop)
                or not isinstance(record.get("sha256"), dict)
                or set(record["sha256"]) != files
            ):
                raise damaged(
                    f"has no valid record of complete chunk {chunk} (items [{start}, {stop}))"
                )

    @staticmethod
    def _chunk_items(meta: dict[str, Any], chunk: int) -> tuple[int, int]:
        """The items ``[start, stop)`` of chunk ``chunk`` of the collection ``meta`` describes."""
        per_chunk = meta["policies_per_chunk"] * meta["trajectories_per_policy"]
        capacity = meta["num_policies"] * meta["trajectories_per_policy"]
        return chunk * per_chunk, min((chunk + 1) * per_chunk, capacity)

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
                raise _damaged(file, self.path, "is missing")
            size = file.stat().st_size
            if size != expected:
                raise _damaged(
                    file,
                    self.path,
                    f"has {size} bytes, expected {expected} (shape {list(shape)}, {dtype}; "
                    "truncated or overwritten)",
                )

    def _open(self, *, writable: bool) -> None:
        """Map the storage files: the writer's shared mappings, or the readers' views.

        ``writable=True`` maps the files shared (``r+``) for :meth:`write_chunk`
        only; nothing a reader gets sees these mappings. ``writable=False``
        (re)maps them copy-on-write for :attr:`buffer` and :meth:`trajectories`:
        an in-place edit of a view changes memory, never the files.
        """
        arrays, tensors = {}, {}
        for key, file, dtype, shape in self._entries():
            np_dtype = torch.empty((), dtype=dtype).numpy().dtype
            array = np.memmap(file, dtype=np_dtype, mode="r+" if writable else "c", shape=shape)
            arrays[_file_of(key)] = array
            tensors[tuple(key)] = torch.from_numpy(array)
        if writable:
            self._arrays, self._writable = arrays, True
            return
        batch = [self.capacity, *self.meta["storage"]["batch_shape"]]
        data = TensorDict(batch_size=batch)
        for key, tensor in tensors.items():
            data.set(key, tensor)
        self._data = data
        self._refresh_buffer()

    def close_writer(self) -> None:
        """Flush and drop the writer's mappings (:meth:`write_chunk` reopens them if needed)."""
        for array in self._arrays.values():
            array.flush()
        self._arrays, self._writable = {}, False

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
            for chunk in sorted(self.meta["completed_chunks"]):
                record = self.meta["chunks"][str(chunk)]
                length = (record["stop"] - record["start"]) * row
                if (
                    sha256_file(file, record["start"] * row, length)
                    != record["sha256"][_file_of(key)]
                ):
                    raise _damaged(
                        file,
                        self.path,
                        f"does not hold what chunk {chunk} wrote (SHA-256 mismatch)",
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
        self.close_writer()
        self._data = None
        self._refresh_buffer()
        self.save_meta(
            {**self.meta, "storage": {"capacity": self.capacity, **layout}, "chunks": {}}
        )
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
        ``meta.json`` records the chunk with the SHA-256 of its bytes. Readers
        then get fresh copy-on-write views of the files.

        Args:
            chunk: the chunk, an int in ``[0, num_chunks)``.
            start: its first item (``chunk * policies_per_chunk * trajectories_per_policy``).
            trajectories: the chunk's items, exactly the chunk's item range.

        Raises:
            ValueError: if ``chunk`` is not a chunk of the collection, the items
                are not exactly its items, or their keys, shapes or dtypes differ
                from the chunks already stored.
        """
        if not _is_int(chunk) or chunk >= self.meta["num_chunks"]:
            raise ValueError(
                f"chunk must be an int in [0, {self.meta['num_chunks']}) (the collection's "
                f"chunks), got {chunk!r}."
            )
        expected = self._chunk_items(self.meta, chunk)
        if not _is_int(start) or not isinstance(trajectories, TensorDictBase):
            raise ValueError(
                f"write_chunk takes an int start and a TensorDict of trajectories, got "
                f"start={start!r} and {type(trajectories).__name__}."
            )
        stop = start + (trajectories.shape[0] if trajectories.batch_dims else 0)
        if (start, stop) != expected:
            raise ValueError(
                f"chunk {chunk} holds items [{expected[0]}, {expected[1]}) of the store in "
                f"{str(self.path)!r}, got items [{start}, {stop})."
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
        record = {"start": start, "stop": stop, "sha256": digests}
        self.save_meta(
            {
                **self.meta,
                "chunks": {**self.meta["chunks"], str(chunk): record},
                "completed_chunks": sorted({*self.meta["completed_chunks"], chunk}),
            }
        )
        self._open(writable=False)  # fresh copy-on-write views for the readers

    def save_meta(self, meta: dict[str, Any] | None = None) -> None:
        """Write ``meta`` (default: :attr:`meta`) atomically, then make it :attr:`meta`.

        :attr:`meta` changes only once the file holds the new content: an
        error (or a kill) while writing leaves both as they were.
        """
        meta = self.meta if meta is None else meta
        self.path.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.path / META_FILE, meta)
        self.meta = meta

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
