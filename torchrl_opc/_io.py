"""Files the package writes and reads: atomic writes, JSON, checksums, a directory lock.

* :func:`atomic_write` (and :func:`write_bytes_atomic`, :func:`write_json_atomic`,
  :func:`torch_save_atomic`): a file is replaced by its new content entirely or
  not at all, through a uniquely named temporary file in the same directory
  (two writers never share one) and ``os.replace``;
* :func:`read_json`: JSON whose errors name the file;
* :func:`sha256_file`, :func:`sha256_bytes`: checksums recorded beside what is written;
* :func:`safe_torch_load`: ``torch.load(weights_only=True)`` (tensors and plain
  containers only, never arbitrary pickled objects), its errors naming the file;
* :class:`DirectoryLock`: an advisory, non-blocking ``flock`` on a file of a directory.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import io
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import torch

__all__ = [
    "DirectoryLock",
    "atomic_write",
    "read_json",
    "safe_torch_load",
    "sha256_bytes",
    "sha256_file",
    "torch_save_atomic",
    "write_bytes_atomic",
    "write_json_atomic",
]

_HASH_BLOCK = 1 << 22


def _fsync_directory(directory: Path) -> None:
    """Persist a rename in ``directory`` (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> None:
    """Replace ``path`` by what ``write`` writes to a binary file object, atomically.

    ``write`` writes to a temporary file created (``tempfile.mkstemp``) in the
    directory of ``path``; the file is flushed, ``fsync``-ed and renamed onto
    ``path`` with ``os.replace``. Readers see the old content or the new one,
    never a part; concurrent writers never share a temporary file; an error
    (or ``KeyboardInterrupt``) in ``write`` leaves ``path`` as it was and
    removes the temporary file.

    Args:
        path: the file to write; its directory must exist.
        write: called once with the open temporary file.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_opc._io import atomic_write
        >>> path = Path(tempfile.mkdtemp()) / "greeting.txt"
        >>> atomic_write(path, lambda file: file.write(b"hello"))
        >>> path.read_bytes()
        b'hello'
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_directory(path.parent)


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
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(
            f"{str(path)!r} (the {what}) is not valid JSON ({error}): the file is damaged; "
            "restore it from a backup, or delete its directory and write it again."
        ) from None


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of the file ``path``, read in blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        while block := file.read(_HASH_BLOCK):
            digest.update(block)
    return digest.hexdigest()


def sha256_bytes(data: bytes | bytearray | memoryview) -> str:
    """Hex SHA-256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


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


class DirectoryLock:
    """An advisory, non-blocking, exclusive lock on a directory (``fcntl.flock``).

    Use as a context manager. The lock is a file ``name`` in ``directory``
    (created if missing, never deleted); the operating system releases it when
    the holder exits, even if it is killed. A second holder, in this process
    or another, gets a ``RuntimeError`` naming the directory instead of waiting.

    Args:
        directory: the directory (it must exist).
        purpose: what the holder does, for the error message (e.g. ``"collecting"``).
        name: the lock file's name.

    Examples:
        >>> import tempfile
        >>> from torchrl_opc._io import DirectoryLock
        >>> path = tempfile.mkdtemp()
        >>> with DirectoryLock(path, "writing"):
        ...     try:
        ...         DirectoryLock(path, "writing").acquire()
        ...     except RuntimeError as error:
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
        """Take the lock, or raise a ``RuntimeError`` if another holder has it."""
        if self._fd is not None:
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            os.close(fd)
            if error.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RuntimeError(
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
            try:
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)

    def __enter__(self) -> DirectoryLock:
        self.acquire()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.release()
