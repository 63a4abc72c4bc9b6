"""A directory of trajectories: only their valid steps, flat, on memory-mapped files.

Steps are stored flat and unpadded, in TorchRL's conventions: one row per
env step, trajectory after trajectory in policy-major order (trajectory
``policy_id * trajectories_per_policy + trajectory_id``), each row tagged with
its trajectory's index in ``("collector", "traj_ids")`` (what TorchRL's
collectors write and its ``SliceSampler`` reads; the policy is
``traj_ids // trajectories_per_policy``), beside the env's per-step keys
(``"observation"``, ``"action"``, ``("next", ...)``). The padded ``[num_policies,
trajectories_per_policy, T]`` view the curation scores and the losses read is
built on demand by :meth:`TrajectoryStore.trajectories`, with TorchRL's
boolean ``("collector", "mask")`` of valid steps (:data:`MASK_KEY`).

Layout of the directory::

    store/
        meta.json      what was collected, the per-step layout of the files, and
                       each committed chunk (its trajectories, its steps, the
                       SHA-256 of its bytes in every file and of the layout it
                       was written with); written atomically
        storage/       one raw C-order file per key, ``[num_steps, ...]``
                       (``observation.memmap``, ``next/observation.memmap``, ...)
        .lock          held by the collector writing the store

Chunks are committed in order: chunk ``c``'s steps are appended to every file
and flushed, then ``meta.json`` records them. Bytes past the committed steps
(an interrupted write) are the writer's own and are overwritten by the next
commit. Nothing is ever unpickled: the store reopens its files from the JSON
layout. Opening checks every file's size, that the stored trajectory ids are
those of the committed chunks' range, and that ``meta.json`` still describes the bytes as
each chunk wrote them: a chunk's record holds the SHA-256 of its *layout* (the
canonical JSON of everything ``meta.json`` says but the chunk list: dtypes,
per-step shapes, counts, ``max_steps``, ...; and of the chunk's own
trajectories and steps), so an edited dtype or shape is refused without
reading any data. :meth:`TrajectoryStore.verify` (or ``load(...,
verify=True)``) also checks every chunk's data checksums. Loading never
writes, and readers see the files mapped copy-on-write, so an in-place edit of
what they return changes memory only.

A chunk record without ``"layout_sha256"`` is refused as damage: its key
deleted or misspelled would otherwise let an edited dtype through even
``verify=True`` (the data checksums cover the bytes, not how they are read).
Stores of torchrl_opc builds from before the field existed (format version 3
as well) are refused the same way, with the advice to collect them again.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage

from torchrl_opc._checks import is_count
from torchrl_opc._io import (
    DirectoryLock,
    damaged_error,
    read_json,
    sha256_bytes,
    sha256_file,
    write_json_atomic,
)
from torchrl_opc.envs import task_reward

__all__ = ["MASK_KEY", "TRAJECTORY_KEY", "TrajectoryStore"]

META_FILE = "meta.json"
STORAGE_DIR = "storage"
LOCK_FILE = ".lock"
FORMAT = "torchrl_opc.TrajectoryStore"
FORMAT_VERSION = 3
TRAJECTORY_KEY = ("collector", "traj_ids")
MASK_KEY = ("collector", "mask")
"""The valid steps of padded trajectories, as TorchRL's collectors mark them."""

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
_COLLECTION_FIELDS = ("num_policies", "trajectories_per_policy", "policies_per_chunk")
LAYOUT_FIELD = "layout_sha256"
"""The chunk record's SHA-256 of the layout it was written with (see :func:`layout_digest`)."""
_SHA256 = re.compile(r"[0-9a-f]{64}")


def _damaged(file: Path, store: Path, problem: str) -> ValueError:
    """The error of a damaged file ``file`` of the store in ``store``."""
    return damaged_error(file, problem, f"the trajectory store in {str(store)!r}", _REMEDY)


def file_of(key: list[str]) -> str:
    """The storage file of a (nested) key, relative to ``storage/``."""
    return "/".join(key) + ".memmap"


def _sorted_keys(steps: TensorDictBase) -> list[list[str]]:
    keys = steps.keys(include_nested=True, leaves_only=True)
    return sorted([k] if isinstance(k, str) else list(k) for k in keys)


def _layout_of(steps: TensorDictBase) -> list[dict[str, Any]]:
    """The JSON layout of flat steps: each leaf's per-step shape and dtype."""
    entries = []
    for key in _sorted_keys(steps):
        if not all(_KEY_PART.fullmatch(part) for part in key):
            raise ValueError(f"trajectory key {key} cannot name a storage file.")
        value = steps.get(tuple(key))
        if value.dtype not in _DTYPE_NAMES:
            raise ValueError(f"trajectory key {key} has unsupported dtype {value.dtype}.")
        entries.append(
            {"key": key, "shape": list(value.shape[1:]), "dtype": _DTYPE_NAMES[value.dtype]}
        )
    return entries


def layout_digest(meta: dict[str, Any], record: dict[str, Any]) -> str:
    """SHA-256 of how the bytes of the chunk ``record`` of the store ``meta`` are read.

    The canonical JSON (sorted keys, no spaces, ASCII) of everything ``meta``
    says but its chunk list (the format, the storage layout's keys, dtypes and
    per-step shapes, the counts, ``max_steps``, the env, ...) and of the
    chunk's own trajectories and steps. Written with every chunk since this
    field exists (a record's ``"layout_sha256"``), checked when the store is
    opened and by :meth:`TrajectoryStore.verify`.

    Args:
        meta: the store's description (``meta.json``).
        record: the chunk's record (its ``"items"`` and ``"steps"`` are used).
    """
    described = {key: value for key, value in meta.items() if key != "chunks"}
    payload = {"meta": described, "items": record["items"], "steps": record["steps"]}
    text = json.dumps(
        payload, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )
    return sha256_bytes(text.encode())


def _layout_field_ok(record: dict[str, Any]) -> bool:
    """Whether a chunk record's layout checksum is a hex SHA-256, or absent.

    Absent is refused by :meth:`TrajectoryStore._check_layout`, with its own message.
    """
    value = record.get(LAYOUT_FIELD)
    return LAYOUT_FIELD not in record or (isinstance(value, str) and bool(_SHA256.fullmatch(value)))


def _row_bytes(entry: dict[str, Any]) -> int:
    return math.prod(entry["shape"]) * torch.empty((), dtype=_DTYPES[entry["dtype"]]).element_size()


_VERIFIED: set[tuple] = set()
"""(path, SHA-256 of its meta.json, size and mtime of each data file) of every store this
process verified: a file changed since (a notebook's process outlives an edit) is verified again."""


class TrajectoryStore:
    """Trajectories of a policy population, persisted in a directory (valid steps only).

    Built by :class:`~torchrl_opc.collectors.PolicyPopulationCollector`; open an
    existing one with :meth:`load`. :attr:`buffer` is a plain TorchRL
    ``TensorDictReplayBuffer`` over the committed steps, one item per step;
    sample whole sub-trajectories from it with TorchRL's
    ``SliceSampler(traj_key=("collector", "traj_ids"))``.

    Args:
        path: the store's directory.
        meta: what was collected (env, task, counts, seed, padded length
            ``max_steps``, ...) and, for an existing store, its layout and
            committed chunks (as :meth:`load` reads them).
        batch_size: default sample size of :attr:`buffer` (``None``: pass it to ``sample``).

    Examples:
        >>> import tempfile, torch
        >>> from torchrl_opc.collectors import PolicyPopulationCollector
        >>> from torchrl_opc.modules import PolicyPopulation, PolicySpec
        >>> pop = PolicyPopulation.uniform(
        ...     PolicySpec.for_env("hopper"), 3, generator=torch.Generator().manual_seed(0)
        ... )
        >>> tmp = tempfile.TemporaryDirectory()
        >>> path = tmp.name
        >>> store = PolicyPopulationCollector(
        ...     "hopper", pop, trajectories_per_policy=2, storage_dir=path, progress=False
        ... ).collect()
        >>> store.trajectories().batch_size  # padded on read
        torch.Size([3, 2, 1000])
        >>> mask = store.trajectories()["collector", "mask"]  # the valid steps
        >>> store.num_steps == int(mask.sum()) == len(store.buffer)
        True
        >>> store.episode_returns("forward").shape
        torch.Size([3, 2])
        >>> TrajectoryStore.load(path, verify=True).meta["num_policies"]
        3
        >>> tmp.cleanup()
    """

    def __init__(
        self, path: str | os.PathLike, meta: dict[str, Any], batch_size: int | None = None
    ):
        self.path = Path(path)
        self.meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "chunks": [],
            "storage": None,
            **meta,
        }  # a copy: the caller's dict is left as it was
        self.batch_size = batch_size
        self.capacity = self.meta["num_policies"] * self.meta["trajectories_per_policy"]
        self._steps: TensorDict | None = None  # the readers' copy-on-write mappings
        # What keeps a collector's own temporary directory alive (see the collector).
        self.temporary_directory: object | None = None
        self._lengths = torch.zeros(0, dtype=torch.int64)
        self._refresh()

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
            verify: also check the SHA-256 of every committed chunk (reads all the
                data), once per process and state of the files (:meth:`verify`
                with ``once=True``: a store a stage or collector verified in this
                process is not read again; a changed file is).

        Raises:
            ValueError: if ``path`` is not a trajectory store, or it is damaged
                or of another format version (the message names the file and
                what to do).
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
            store.verify(once=True)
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
        version = meta.get("format_version")
        if version != FORMAT_VERSION or isinstance(version, bool):
            raise ValueError(
                f"{str(meta_file)!r} has format_version {version!r}; this torchrl_opc reads "
                f"version {FORMAT_VERSION} (valid steps only; version 2 padded every "
                "trajectory, and its initial states were seeded per chunk): delete that "
                "directory and rerun its collector."
            )
        for name in (*_COLLECTION_FIELDS, "num_chunks", "max_steps"):
            if not is_count(meta.get(name), 1):
                raise damaged(f"has {name}={meta.get(name)!r}, expected a positive int")
        expected_chunks = math.ceil(meta["num_policies"] / meta["policies_per_chunk"])
        if meta["num_chunks"] != expected_chunks:
            raise damaged(
                f"has num_chunks={meta['num_chunks']}, but {meta['num_policies']} policies in "
                f"chunks of {meta['policies_per_chunk']} make {expected_chunks}"
            )
        chunks, storage = meta.get("chunks"), meta.get("storage")
        if not isinstance(chunks, list) or len(chunks) > meta["num_chunks"]:
            raise damaged(f"has chunks={chunks!r}, expected a list of committed chunks")
        if storage is None:
            if chunks:
                raise damaged("lists committed chunks but no storage layout")
            return
        if not isinstance(storage, dict) or not isinstance(storage.get("keys"), list):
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
                or not all(is_count(n) for n in entry["shape"])
            ):
                raise damaged(f"has a malformed storage entry {entry!r}")
            files.add(file_of(entry["key"]))
        ids_entry = [e for e in storage["keys"] if tuple(e["key"]) == TRAJECTORY_KEY]
        if not ids_entry:
            raise damaged(f"has no {TRAJECTORY_KEY} entry in its storage layout")
        if ids_entry[0]["dtype"] != "int64" or ids_entry[0]["shape"] != []:
            raise damaged(
                f"has a {TRAJECTORY_KEY} entry {ids_entry[0]!r}, expected int64 of shape []"
            )
        steps = 0
        for chunk, record in enumerate(chunks):
            items = TrajectoryStore._chunk_items(meta, chunk)
            if (
                not isinstance(record, dict)
                or record.get("items") != list(items)
                or not isinstance(record.get("steps"), list)
                or len(record["steps"]) != 2
                or record["steps"][0] != steps
                or not is_count(record["steps"][1], steps + items[1] - items[0])
                or not isinstance(record.get("sha256"), dict)
                or set(record["sha256"]) != files
                or not _layout_field_ok(record)
            ):
                raise damaged(
                    f"has no valid record of chunk {chunk} (trajectories [{items[0]}, "
                    f"{items[1]}), steps from {steps})"
                )
            steps = record["steps"][1]
        TrajectoryStore._check_layout(meta_file, meta)

    @staticmethod
    def _check_layout(meta_file: Path, meta: dict[str, Any]) -> None:
        """Refuse a ``meta.json`` that no longer describes the bytes as its chunks wrote them.

        Cheap (no data is read): each chunk record's :data:`LAYOUT_FIELD` is
        compared with :func:`layout_digest` of ``meta``; a record without it is
        refused (a deleted checksum is damage, not nothing to check).
        """
        for chunk, record in enumerate(meta["chunks"]):
            if LAYOUT_FIELD not in record:
                raise _damaged(
                    meta_file,
                    meta_file.parent,
                    f"has no {LAYOUT_FIELD!r} in the record of chunk {chunk} (deleted or "
                    "misspelled, or the store was written by a torchrl_opc from before that "
                    "checksum existed), so nothing says its bytes are read as they were written",
                )
            if record[LAYOUT_FIELD] != layout_digest(meta, record):
                raise _damaged(
                    meta_file,
                    meta_file.parent,
                    f"does not hold the layout chunk {chunk} was written with (its dtypes, "
                    "shapes, counts or other fields were changed since: SHA-256 mismatch), so "
                    "its bytes would be read as other values",
                )

    @staticmethod
    def _chunk_items(meta: dict[str, Any], chunk: int) -> tuple[int, int]:
        """The trajectories ``[start, stop)`` of chunk ``chunk`` of the collection ``meta``."""
        per_chunk = meta["policies_per_chunk"] * meta["trajectories_per_policy"]
        capacity = meta["num_policies"] * meta["trajectories_per_policy"]
        return chunk * per_chunk, min((chunk + 1) * per_chunk, capacity)

    @property
    def num_complete_chunks(self) -> int:
        """Chunks committed so far (chunks ``0, 1, ...``: they are committed in order)."""
        return len(self.meta["chunks"])

    @property
    def complete(self) -> bool:
        """Whether every chunk of the collection has been written."""
        return self.num_complete_chunks == self.meta["num_chunks"]

    @property
    def num_steps(self) -> int:
        """Valid steps stored (in every file)."""
        return self.meta["chunks"][-1]["steps"][1] if self.meta["chunks"] else 0

    @property
    def nbytes(self) -> int:
        """Bytes of the committed steps in the storage files (``meta.json`` excluded)."""
        if self.meta["storage"] is None:
            return 0
        return self.num_steps * sum(entry[-1] for entry in self._entries())

    def _entries(self) -> list[tuple[list[str], Path, torch.dtype, list[int], int]]:
        """``(key, file, dtype, per-step shape, bytes per step)`` of every stored key."""
        if self.meta["storage"] is None:
            return []
        return [
            (
                entry["key"],
                self.path / STORAGE_DIR / file_of(entry["key"]),
                _DTYPES[entry["dtype"]],
                entry["shape"],
                _row_bytes(entry),
            )
            for entry in self.meta["storage"]["keys"]
        ]

    def _check_sizes(self) -> None:
        """Refuse missing files, and files shorter than the committed steps."""
        for _, file, dtype, shape, row in self._entries():
            expected = self.num_steps * row
            if not file.is_file():
                raise _damaged(file, self.path, "is missing")
            size = file.stat().st_size
            if size < expected:
                raise _damaged(
                    file,
                    self.path,
                    f"has {size} bytes, expected at least {expected} ({self.num_steps} steps "
                    f"of shape {shape}, {dtype}; truncated)",
                )

    def _refresh(self) -> None:
        """(Re)map the committed steps copy-on-write and point :attr:`buffer` at them."""
        steps = None
        if self.num_steps:
            self._check_sizes()
            steps = TensorDict(batch_size=[self.num_steps])
            for key, file, dtype, shape, _ in self._entries():
                np_dtype = torch.empty((), dtype=dtype).numpy().dtype
                array = np.memmap(file, dtype=np_dtype, mode="c", shape=(self.num_steps, *shape))
                steps.set(tuple(key), torch.from_numpy(array))
        self._steps = steps
        if steps is None:
            self._lengths = torch.zeros(0, dtype=torch.int64)
        else:
            num_items = self._chunk_items(self.meta, self.num_complete_chunks - 1)[1]
            ids = steps.get(TRAJECTORY_KEY)
            self._check_trajectory_ids(ids, num_items)
            self._lengths = torch.bincount(ids, minlength=num_items)
        storage = (
            TensorStorage(steps)
            if steps is not None
            else TensorStorage(None, max_size=max(1, self.capacity))
        )
        self.buffer = TensorDictReplayBuffer(storage=storage, batch_size=self.batch_size)

    def _check_trajectory_ids(self, ids: torch.Tensor, num_items: int) -> None:
        """Refuse stored trajectory ids outside ``[0, num_items)``, before counting them."""
        low, high = (int(value) for value in torch.aminmax(ids))
        if low < 0 or high >= num_items:
            raise _damaged(
                self.path / STORAGE_DIR / file_of(list(TRAJECTORY_KEY)),
                self.path,
                f"holds ids from {low} to {high}, expected trajectory ids in [0, {num_items}) "
                f"(the trajectories of the {self.num_complete_chunks} committed chunks)",
            )

    def verify(self, once: bool = False) -> None:
        """Check every committed chunk's checksums: its layout's, then its bytes' in every file.

        Reads all the data. A chunk record without its layout checksum is
        refused (see the module's docstring).

        Args:
            once: skip the check if this process has verified the store at this
                path with this ``meta.json`` and its data files at their present
                sizes and modification times already (the pipeline's stages, a
                collector's :meth:`collect` and a resumed collection verify once
                per process and state of the files).

        Raises:
            ValueError: naming ``meta.json`` if it no longer describes a chunk's
                bytes as they were written, or the first file and chunk whose
                bytes differ from what was written.
        """
        if not self.num_steps:
            return
        files = tuple(
            (str(file), stat.st_size, stat.st_mtime_ns)
            for _, file, _, _, _ in self._entries()
            for stat in [file.stat()]
        )
        verified = (
            str(self.path.resolve()),
            sha256_bytes(json.dumps(self.meta, sort_keys=True).encode()),
            files,
        )
        if once and verified in _VERIFIED:
            return
        self._verify()
        _VERIFIED.add(verified)

    def _verify(self) -> None:
        self._check_layout(self.path / META_FILE, self.meta)
        self._check_sizes()
        for key, file, _, _, row in self._entries():
            for chunk, record in enumerate(self.meta["chunks"]):
                start, stop = record["steps"]
                digest = sha256_file(file, start * row, (stop - start) * row)
                if digest != record["sha256"][file_of(key)]:
                    raise _damaged(
                        file,
                        self.path,
                        f"does not hold what chunk {chunk} wrote (SHA-256 mismatch)",
                    )

    # ------------------------------------------------------------------ writing

    def writer_lock(self) -> DirectoryLock:
        """The advisory lock a writer holds on the store's directory (created if needed).

        See :class:`torchrl_opc._io.DirectoryLock`.
        """
        self.path.mkdir(parents=True, exist_ok=True)
        return DirectoryLock(self.path, "a collector is writing the trajectory store", LOCK_FILE)

    def write_chunk(self, chunk: int, steps: TensorDictBase) -> None:
        """Append chunk ``chunk``'s steps to the files and commit it (atomically).

        Chunks are committed in order. The bytes are flushed to disk before
        ``meta.json`` records the chunk with the SHA-256 of its bytes; a write
        interrupted before that leaves the store as it was (its bytes past the
        committed steps are overwritten by the next commit). Readers then get
        fresh copy-on-write views of the files.

        Args:
            chunk: the chunk, the number of chunks already committed.
            steps: its valid steps, flat ``[num_steps]``, trajectory after
                trajectory (non-decreasing ``("collector", "traj_ids")``, each
                of the chunk's trajectories present).

        Raises:
            ValueError: if ``chunk`` is not the next chunk, ``steps`` are not
                exactly its trajectories in order, or their keys, shapes or
                dtypes differ from the chunks already stored.
        """
        if chunk != self.num_complete_chunks or not is_count(chunk):
            raise ValueError(
                f"chunk must be the next chunk of the store in {str(self.path)!r} "
                f"({self.num_complete_chunks}; chunks are committed in order), got {chunk!r}."
            )
        if chunk >= self.meta["num_chunks"]:
            raise ValueError(f"the store in {str(self.path)!r} is complete; got chunk {chunk}.")
        if not isinstance(steps, TensorDictBase) or steps.batch_dims != 1:
            raise ValueError(
                f"steps must be a TensorDict of flat steps [num_steps], got "
                f"{type(steps).__name__} {getattr(steps, 'batch_size', '')}."
            )
        self._check_chunk_steps(chunk, steps)
        layout = _layout_of(steps)
        if self.meta["storage"] is None:
            self.save_meta({**self.meta, "storage": {"keys": layout}})
        elif layout != self.meta["storage"]["keys"]:
            raise ValueError(
                f"chunk {chunk} has layout {layout}, but the store in {str(self.path)!r} "
                f"holds {self.meta['storage']['keys']}."
            )
        start = self.num_steps
        digests = {}
        entries = self._entries()
        for _, file, *_ in entries:  # every file checked before the first byte is written
            self._refuse_link_out(file)
        for key, file, _, _, row in entries:
            data = steps.get(tuple(key)).detach().cpu().contiguous().numpy()
            file.parent.mkdir(parents=True, exist_ok=True)
            with open(file, "r+b" if file.exists() else "wb") as handle:
                handle.truncate(start * row)  # past the committed steps: the writer's own bytes
                handle.seek(start * row)
                handle.write(memoryview(data).cast("B"))
                handle.flush()
                os.fsync(handle.fileno())
            digests[file_of(key)] = sha256_bytes(memoryview(data).cast("B"))
        items = self._chunk_items(self.meta, chunk)
        record = {"items": list(items), "steps": [start, start + len(steps)], "sha256": digests}
        record[LAYOUT_FIELD] = layout_digest(self.meta, record)
        self.save_meta({**self.meta, "chunks": [*self.meta["chunks"], record]})
        self._refresh()

    def _refuse_link_out(self, file: Path) -> None:
        """Refuse to write ``file`` through a symbolic link leading out of the store."""
        root = self.path.resolve()
        for part in (file, *file.parents):
            if part == self.path:
                break
            if part.is_symlink() and not part.resolve().is_relative_to(root):
                raise ValueError(
                    f"{str(part)!r} is a symbolic link to {str(part.resolve())!r}, outside the "
                    f"trajectory store in {str(self.path)!r}: refusing to write through it "
                    "(the bytes there are not the store's to truncate). Replace the link by "
                    "the file, or link the store's whole directory instead."
                )

    def _check_chunk_steps(self, chunk: int, steps: TensorDictBase) -> None:
        """Refuse steps that are not exactly chunk ``chunk``'s trajectories, in order."""
        if TRAJECTORY_KEY not in steps.keys(include_nested=True):
            raise ValueError(f"steps must hold {TRAJECTORY_KEY} (each step's trajectory).")
        ids = steps.get(TRAJECTORY_KEY)
        start, stop = self._chunk_items(self.meta, chunk)
        if ids.dtype != torch.int64 or ids.ndim != 1:
            raise ValueError(
                f"steps[{TRAJECTORY_KEY}] must be int64 [num_steps], got {ids.dtype} "
                f"{list(ids.shape)}."
            )
        if (
            not len(ids)
            or int(ids.min()) != start
            or int(ids.max()) != stop - 1  # checked before counting: no huge bincount
            or bool((ids[1:] < ids[:-1]).any())
            or bool((torch.bincount(ids - start, minlength=stop - start) == 0).any())
        ):
            raise ValueError(
                f"chunk {chunk} holds trajectories [{start}, {stop}) of the store in "
                f"{str(self.path)!r}, in order and each with at least one step; got steps of "
                f"trajectories {ids.unique().tolist()[:8]}..."
            )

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
        """Trajectories stored."""
        return len(self._lengths)

    def _check_complete(self) -> None:
        if not self.complete:
            raise RuntimeError(
                f"the store in {str(self.path)!r} is incomplete "
                f"({self.num_complete_chunks}/{self.meta['num_chunks']} chunks): "
                "rerun its collector with the same arguments to finish it."
            )

    def steps(self) -> TensorDictBase:
        """Every stored step, a memory-mapped flat ``[num_steps]`` view (copy-on-write)."""
        self._check_complete()
        return self._steps

    def trajectory_lengths(self) -> torch.Tensor:
        """Stored steps of every trajectory, ``[num_policies, trajectories_per_policy]``."""
        self._check_complete()
        return self._lengths.view(self.meta["num_policies"], -1)

    def trajectories(
        self, keys: list[str | tuple[str, ...]] | None = None, *, policies: Any = None
    ) -> TensorDict:
        """The padded ``[num_policies, trajectories_per_policy, T]`` view, built in memory.

        Steps after a trajectory's end are zeros; ``("collector", "mask")`` marks the valid
        ones. The padding is allocated zero-filled by the OS, so it costs RAM
        only where a memory page also holds valid steps: roughly the valid
        steps' size for short episodes, ``M * n * T`` rows for long ones.
        ``T`` is the env's episode limit (divided by the collector's
        ``downsample``, rounded up).

        Args:
            keys: the per-step keys to pad (default: all); the int32
                ``"policy_id"`` and ``"trajectory_id"`` of every step and the
                ``("collector", "mask")`` (:data:`MASK_KEY`) are always included.
            policies: a subset of the policies (a slice, or indices as
                ``torch.Tensor.__getitem__`` takes them); default: all.
        """
        self._check_complete()
        n, length = self.meta["trajectories_per_policy"], self.meta["max_steps"]
        policy_ids = torch.arange(self.meta["num_policies"])
        policy_ids = policy_ids[policies if policies is not None else slice(None)].reshape(-1)
        items = (policy_ids[:, None] * n + torch.arange(n)).reshape(-1)
        lengths = self._lengths[items]
        offsets = torch.cumsum(self._lengths, 0) - self._lengths
        # The flat rows of the selected trajectories and their padded positions.
        starts = torch.cumsum(lengths, 0) - lengths
        within = torch.arange(int(lengths.sum())) - torch.repeat_interleave(starts, lengths)
        rows = torch.repeat_interleave(offsets[items], lengths) + within
        position = torch.repeat_interleave(torch.arange(len(items)), lengths) * length + within
        wanted = None if keys is None else {k if isinstance(k, tuple) else (k,) for k in keys}
        out = TensorDict(batch_size=[len(items) * length])
        for key, _, dtype, shape, _ in self._entries():
            if tuple(key) == TRAJECTORY_KEY or (wanted is not None and tuple(key) not in wanted):
                continue
            # calloc'ed by NumPy: the OS maps the padding's pages only once written
            np_dtype = torch.empty((), dtype=dtype).numpy().dtype
            padded = torch.from_numpy(np.zeros((len(items) * length, *shape), dtype=np_dtype))
            padded[position] = self._steps.get(tuple(key))[rows]
            out.set(tuple(key), padded)
        mask = torch.zeros(len(items) * length, dtype=torch.bool)
        mask[position] = True
        out.set(MASK_KEY, mask)
        out = out.view(len(policy_ids), n, length)
        shape = (len(policy_ids), n, length)
        out.set("policy_id", policy_ids.to(torch.int32)[:, None, None].expand(shape).clone())
        out.set("trajectory_id", torch.arange(n, dtype=torch.int32)[:, None].expand(shape).clone())
        return out

    def episode_returns(self, task: str) -> torch.Tensor:
        """Undiscounted return of every stored trajectory on ``task``, ``[M, n]``.

        Computed on the flat steps. Exact when the store was collected with
        ``downsample=1``; with a stride ``k`` it sums the rewards of the kept
        steps only.
        """
        steps = self.steps()
        rewards = task_reward(self.meta["env_name"], task, steps).reshape(-1)
        returns = torch.zeros(self.capacity, dtype=torch.float64)  # summed in float64
        returns.index_add_(0, steps.get(TRAJECTORY_KEY), rewards.to(torch.float64))
        return returns.to(rewards.dtype).view(self.meta["num_policies"], -1)
