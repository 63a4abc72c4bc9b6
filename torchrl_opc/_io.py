"""Files the package writes and reads: atomic writes, JSON, checksums, a directory lock.

* :func:`atomic_write` (and :func:`write_bytes_atomic`, :func:`write_json_atomic`,
  :func:`torch_save_atomic`): a file is replaced by its new content entirely or
  not at all, through a uniquely named temporary file in the same directory
  (two writers never share one) and ``os.replace``;
  (new files get the permissions the umask allows, as ``open`` would give them);
* :func:`read_json`: JSON whose errors name the file;
* :func:`sha256_file`, :func:`sha256_bytes`: checksums recorded beside what is written;
* :func:`tensor_digest`, :func:`module_digest`: the package's one way to fingerprint
  a tensor or a module's ``state_dict`` (a run's inputs, recorded to refuse another's);
* :func:`damaged_error`, :func:`check_format_version`: the errors of files that
  are damaged or of another format version, worded alike everywhere;
* :func:`pack_checked`, :func:`unpack_checked`: a ``torch.save``-able record of a
  value serialized with its size and SHA-256, and its checked reading;
* :func:`safe_torch_load`: ``torch.load(weights_only=True)`` (tensors and plain
  containers only, never arbitrary pickled objects), its errors naming the file;
* :class:`DirectoryLock`: an advisory, non-blocking ``flock`` on a file of a directory,
  refused with a :class:`LockedError` while another holder has it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import io
import json
import math
import os
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import torch

__all__ = [
    "DirectoryLock",
    "LockedError",
    "atomic_write",
    "check_format_version",
    "damaged_error",
    "is_checked_record",
    "load_checked",
    "module_digest",
    "pack_checked",
    "read_json",
    "safe_torch_load",
    "save_checked",
    "sha256_bytes",
    "sha256_file",
    "tensor_digest",
    "torch_save_atomic",
    "unpack_checked",
    "write_bytes_atomic",
    "write_json_atomic",
]

_HASH_BLOCK = 1 << 22


def _umask() -> int:
    """The process's umask (read from ``/proc`` where possible, which changes nothing)."""
    with contextlib.suppress(OSError, ValueError), open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _fsync_directory(directory: Path) -> None:
    """Persist a rename in ``directory`` (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> None:
    """Replace ``path`` by what ``write`` writes to a binary file object, atomically.

    ``write`` writes to a temporary file created (``tempfile.mkstemp``) in the
    directory of ``path``; the file is flushed, ``fsync``-ed and renamed onto
    ``path`` with ``os.replace``. Readers see the old content or the new one,
    never a part; concurrent writers never share a temporary file; an error
    (or ``KeyboardInterrupt``) in ``write`` leaves ``path`` as it was and
    removes the temporary file. The file gets the permissions ``open`` gives
    a new file (``0o666`` less the umask), not ``mkstemp``'s ``0o600``.

    Args:
        path: the file to write; its directory must exist.
        write: called once with the open temporary file.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_opc._io import atomic_write
        >>> tmp = tempfile.TemporaryDirectory()
        >>> path = Path(tmp.name) / "greeting.txt"
        >>> atomic_write(path, lambda file: file.write(b"hello"))
        >>> path.read_bytes()
        b'hello'
        >>> tmp.cleanup()
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    file = None
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as raw:
            file = _WriteErrors(raw)
            write(file)
            raw.flush()
            os.fsync(raw.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        cause = error if isinstance(error, OSError) else getattr(file, "error", None)
        if cause is not None and cause.errno in _FULL:  # say so, naming the file
            raise OSError(
                cause.errno,
                f"could not write {str(path)!r}: {os.strerror(cause.errno)} (the disk or the "
                "file size limit is full); nothing was replaced: free some space and run again",
            ) from error
        raise
    _fsync_directory(path.parent)


_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
"""The write errors of a full disk, quota or file size limit."""


class _WriteErrors:
    """A binary file's ``write`` that keeps the ``OSError`` it raised (``.error``).

    ``torch.save`` turns a failed write into a ``RuntimeError`` that names neither
    the file nor the cause ("unexpected pos 896 vs 790"); this keeps the cause.
    """

    def __init__(self, file: IO[bytes]) -> None:
        self._file = file
        self.error: OSError | None = None

    def write(self, data) -> int:
        try:
            return self._file.write(data)
        except OSError as error:
            self.error = error
            raise

    def __getattr__(self, name: str):
        return getattr(self._file, name)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically (see :func:`atomic_write`)."""
    atomic_write(path, lambda file: file.write(data))


def write_json_atomic(path: str | os.PathLike, payload: Any) -> None:
    """Replace ``path`` by ``payload`` as indented, key-sorted JSON, atomically."""
    text = json.dumps(payload, indent=1, sort_keys=True, allow_nan=False)
    write_bytes_atomic(path, text.encode())


def torch_save_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Replace ``path`` by ``torch.save(obj)`` atomically (see :func:`atomic_write`)."""
    atomic_write(path, lambda file: torch.save(obj, file))


def read_json(path: str | os.PathLike, what: str) -> Any:
    """The JSON content of ``path``; a ``ValueError`` naming the file if it is not JSON.

    Args:
        path: the file.
        what: what the file is, for the error message (e.g. ``"trajectory store manifest"``).
    """
    path = Path(path)
    try:
        return json.loads(path.read_bytes())
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as error:
        raise ValueError(
            f"{str(path)!r} (the {what}) is not valid JSON ({error}): the file is damaged; "
            "restore it from a backup, or delete its directory and write it again."
        ) from None


def sha256_file(path: str | os.PathLike, offset: int = 0, length: int | None = None) -> str:
    """Hex SHA-256 of ``length`` bytes of the file ``path`` from ``offset``, read in blocks.

    Args:
        path: the file.
        offset: the first byte hashed.
        length: how many bytes to hash (``None``: to the end of the file); a file
            that ends before hashes only the bytes it has.
    """
    digest = hashlib.sha256()
    left = math.inf if length is None else length
    with open(path, "rb") as file:
        file.seek(offset)
        while left and (block := file.read(int(min(left, _HASH_BLOCK)))):
            digest.update(block)
            left -= len(block)
    return digest.hexdigest()


def sha256_bytes(data: bytes | bytearray | memoryview) -> str:
    """Hex SHA-256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def tensor_digest(tensor: torch.Tensor, algorithm: str = "sha256") -> str:
    """Hex digest of a tensor's bytes (on the CPU, contiguous).

    Its dtype and shape are recorded beside where they matter; cast first to hash
    values rather than storage.

    Args:
        tensor: the tensor.
        algorithm: a :mod:`hashlib` algorithm (``"sha1"`` where older records used it).

    Examples:
        >>> tensor_digest(torch.zeros(2)) == tensor_digest(torch.zeros(2))
        True
    """
    return hashlib.new(algorithm, _tensor_bytes(tensor)).hexdigest()


def module_digest(
    module: torch.nn.Module, algorithm: str = "sha256", *, prefix: str = "", layout: bool = True
) -> str:
    """Hex digest of a module's ``state_dict``.

    Its names (sorted), bytes and, with ``layout``, each entry's dtype and shape.

    Args:
        module: the module.
        algorithm: a :mod:`hashlib` algorithm.
        prefix: text hashed first (e.g. the module's class name).
        layout: hash each entry's ``"name|dtype|shape|"`` (``False``: its name only, as
            older records did).

    Examples:
        >>> module_digest(torch.nn.Linear(2, 1)) != module_digest(torch.nn.Linear(2, 1))
        True
    """
    digest = hashlib.new(algorithm, prefix.encode())
    for name, value in sorted(module.state_dict().items()):
        if not isinstance(value, torch.Tensor):
            digest.update(name.encode())
            continue
        digest.update((f"{name}|{value.dtype}|{list(value.shape)}|" if layout else name).encode())
        digest.update(_tensor_bytes(value))
    return digest.hexdigest()


def _tensor_bytes(tensor: torch.Tensor) -> memoryview:
    """The tensor's bytes, without a copy where it is a contiguous CPU tensor."""
    array = tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy()
    return memoryview(array)


def damaged_error(file: str | os.PathLike, problem: str, what: str, remedy: str) -> ValueError:
    """The ``ValueError`` of a damaged file, worded alike everywhere.

    Its message reads ``'<file>' <problem>: <what> is damaged; <remedy>.``

    Args:
        file: the file at fault.
        problem: what is wrong with it (e.g. ``"has 3 bytes, expected 8"``).
        what: what it belongs to (e.g. ``"the trajectory store in '/data/store'"``).
        remedy: what to do (e.g. ``"delete that directory and rerun its collector"``).
    """
    return ValueError(f"{str(file)!r} {problem}: {what} is damaged; {remedy}.")


def check_format_version(file: str | os.PathLike, found: object, expected: int) -> None:
    """Refuse a file whose format version is not ``expected`` (a ``ValueError`` naming it)."""
    if isinstance(found, bool) or found != expected:
        raise ValueError(
            f"{str(file)!r} has format_version {found!r}; this torchrl_opc reads version "
            f"{expected}: use the torchrl_opc that wrote it."
        )


def pack_checked(format: str, version: int, value: Any) -> dict[str, Any]:
    """A record of ``value`` for ``torch.save``: its ``torch.save`` bytes, size and SHA-256.

    Read it back with :func:`unpack_checked`.

    Args:
        format: the record's format name.
        version: its format version.
        value: tensors and plain values.
    """
    buffer = io.BytesIO()
    torch.save(value, buffer)
    data = buffer.getvalue()
    return {
        "format": format,
        "format_version": version,
        "size": len(data),
        "sha256": sha256_bytes(data),
        "payload": torch.frombuffer(bytearray(data), dtype=torch.uint8),
    }


def unpack_checked(
    path: str | os.PathLike, record: Any, format: str, version: int, what: str, remedy: str
) -> Any:
    """The value of a :func:`pack_checked` record read from ``path``, checked.

    Args:
        path: the file the record was read from (named in errors).
        record: what :func:`safe_torch_load` read from it.
        format: the expected format name.
        version: the expected format version.
        what: what the file is (e.g. ``"a PGPETrainer checkpoint"``).
        remedy: what to do if it is damaged.

    Raises:
        ValueError: naming ``path``, if the record is not of ``format``, of
            another version, or its payload's size or SHA-256 differ from the
            recorded ones (or it cannot be read as tensors and plain values).
    """
    if not isinstance(record, dict) or record.get("format") != format:
        raise ValueError(f"{str(path)!r} is not {what} (no {format!r} record).")
    check_format_version(path, record.get("format_version"), version)
    payload = record.get("payload")
    if not isinstance(payload, torch.Tensor) or payload.dtype != torch.uint8 or payload.ndim != 1:
        raise damaged_error(path, "holds no payload", what, remedy)
    data = payload.numpy().tobytes()
    if len(data) != record.get("size"):
        raise damaged_error(
            path, f"holds a {len(data)}-byte payload, expected {record.get('size')}", what, remedy
        )
    if sha256_bytes(data) != record.get("sha256"):
        raise damaged_error(path, "holds a payload that does not match its SHA-256", what, remedy)
    return safe_torch_load(data, f"payload of {what}", name=str(path))


def save_checked(path: str | os.PathLike, format: str, version: int, value: Any) -> None:
    """Write ``value`` to ``path`` atomically as a :func:`pack_checked` record (size, SHA-256).

    Examples:
        >>> import tempfile, torch
        >>> from pathlib import Path
        >>> from torchrl_opc._io import load_checked, save_checked
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = Path(folder) / "state.pt"
        ...     save_checked(path, "demo", 1, {"w": torch.ones(2)})
        ...     load_checked(path, "demo", 1, "a demo state", "delete it")["w"].tolist()
        [1.0, 1.0]
    """
    torch_save_atomic(path, pack_checked(format, version, value))


def load_checked(path: str | os.PathLike, format: str, version: int, what: str, remedy: str) -> Any:
    """The value :func:`save_checked` wrote to ``path``, its format, size and SHA-256 checked.

    Raises:
        ValueError: naming ``path`` (see :func:`unpack_checked`), with ``remedy``.
    """
    record = safe_torch_load(path, what)
    return unpack_checked(path, record, format, version, what, remedy)


_ZIP_MAGIC = b"PK\x03\x04"  # torch.save's zip archive
_MAX_RECORD_PICKLE = 1 << 16  # a record's pickle (its payload is stored beside it)


def is_checked_record(path: str | os.PathLike, format: str) -> bool:
    """Whether ``path`` is a ``torch.save`` zip whose :func:`pack_checked` record names ``format``.

    Cheap: reads the zip magic bytes and the record's small pickle, not the
    payload (and unpickles nothing). Whether the payload is sound is
    :func:`load_checked`'s to say.
    """
    try:
        with open(path, "rb") as file:
            if file.read(len(_ZIP_MAGIC)) != _ZIP_MAGIC:
                return False
        with zipfile.ZipFile(path) as archive:
            records = [i for i in archive.infolist() if i.filename.endswith("/data.pkl")]
            if len(records) != 1 or records[0].file_size > _MAX_RECORD_PICKLE:
                return False
            return format.encode() in archive.read(records[0])
    except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile, EOFError):
        return False


def names_format(path: str | os.PathLike, format: str) -> bool:
    """Whether ``path`` starts as a ``torch.save`` zip naming ``format`` in its first 64 KiB.

    True for a :func:`pack_checked` record whose archive is cut or damaged (so
    :func:`is_checked_record` cannot read it): torch stores the record's small
    pickle uncompressed at the start, where its ``format`` string still is. Tells
    a damaged checkpoint from another program's file.
    """
    try:
        with open(path, "rb") as file:
            head = file.read(_MAX_RECORD_PICKLE)
    except OSError:
        return False
    return head.startswith(_ZIP_MAGIC) and format.encode() in head


def safe_torch_load(source: str | os.PathLike | bytes, what: str, name: str | None = None) -> Any:
    """``torch.load(source, weights_only=True)``: tensors and plain containers only.

    Args:
        source: a file, or the bytes of a ``torch.save``.
        what: what is loaded, for the error message.
        name: the file to name in the message when ``source`` is bytes.

    Raises:
        ValueError: naming the file, if it cannot be read by the weights-only
            loader (damaged, truncated, or holding arbitrary objects).
    """
    label = str(source) if name is None else name
    try:
        data = io.BytesIO(source) if isinstance(source, bytes) else source
        return torch.load(data, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        raise ValueError(
            f"{label!r} (the {what}) cannot be read as tensors and plain values "
            f"({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}): "
            "it is damaged or was not written by torchrl_opc; write it again."
        ) from None


class LockedError(RuntimeError):
    """Raised by :meth:`DirectoryLock.acquire` when another holder has the lock.

    A ``RuntimeError``, so that callers catching that keep working; drivers that
    share work between processes catch this one to leave the work to its holder.
    """


class DirectoryLock:
    """An advisory, non-blocking, exclusive lock on a directory (``fcntl.flock``).

    Use as a context manager. The lock is a file ``name`` in ``directory``
    (created if missing, never deleted); the operating system releases it when
    the holder exits, even if it is killed. A second holder, in this process
    or another, gets a :class:`LockedError` naming the directory instead of
    waiting. A lock file that is a symbolic link is refused (never followed
    out of the directory). On a read-only file system the lock is taken on
    the lock file opened for reading, or, without one, not at all (nothing
    can write there: a finished stage is read back, and a write fails saying
    the file system is read-only).

    Args:
        directory: the directory (it must exist).
        purpose: what the holder does, for the error message (e.g. ``"collecting"``).
        name: the lock file's name.

    Examples:
        >>> import tempfile
        >>> from torchrl_opc._io import DirectoryLock, LockedError
        >>> with tempfile.TemporaryDirectory() as path, DirectoryLock(path, "writing"):
        ...     try:
        ...         DirectoryLock(path, "writing").acquire()
        ...     except LockedError as error:
        ...         print("refused")
        refused
    """

    def __init__(self, directory: str | os.PathLike, purpose: str, name: str = ".lock") -> None:
        self.directory = Path(directory)
        self.purpose = purpose
        self.path = self.directory / name
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock, or raise a :class:`LockedError` if another holder has it."""
        if self._fd is not None:
            return
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as error:
            if error.errno == errno.ELOOP:
                raise ValueError(
                    f"the lock file {str(self.path)!r} is a symbolic link; refusing to follow it "
                    "(it could make a file outside the directory): remove it."
                ) from None
            if error.errno != errno.EROFS:
                raise
            if not self.path.is_file():
                self._fd = -1  # a read-only file system: no writer can come
                return
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            os.close(fd)
            if error.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise LockedError(
                    f"{str(self.directory)!r} is locked by another writer ({self.purpose} "
                    f"there; lock file {str(self.path)!r}): wait for it to finish, or use "
                    "another directory."
                ) from None
            raise
        self._fd = fd

    def release(self) -> None:
        """Give the lock back (a no-op if not held)."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            if fd < 0:  # read-only, without a lock file
                return
            try:
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)

    def __enter__(self) -> DirectoryLock:
        self.acquire()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.release()
