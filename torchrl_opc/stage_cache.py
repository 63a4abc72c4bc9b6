"""The pipeline stages' folder cache: fingerprints, one writer, and removing only one's own.

Each stage of :mod:`torchrl_opc.pipeline` writes into a folder of its own,
beside a fingerprint (a JSON object of the arguments and input digests that
determine its outputs). Before reuse, :func:`fingerprint_problem` says why a
folder's content may not be used (another fingerprint, none, a damaged one);
with ``overwrite=True`` the stage removes only the files it wrote, checked
before the first removal (:func:`remove_tree`, :func:`store_removal`,
:func:`dataset_removal`, :func:`file_removal`); :data:`STAGE_LOCK` keeps one
writer per folder.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Callable
from pathlib import Path

from torchrl_opc._fingerprints import describe_differences, differences
from torchrl_opc._io import DirectoryLock, read_json, safe_torch_load, write_json_atomic
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import CuratedDataset
from torchrl_opc.curation import dataset as curated_dataset
from torchrl_opc.data import trajectory_store

__all__ = [
    "FINGERPRINT_VERSION",
    "STAGE_LOCK",
    "check_own_work_dir",
    "dataset_removal",
    "file_removal",
    "fingerprint_problem",
    "is_fingerprint",
    "loads_as",
    "read_fingerprint",
    "remove_tree",
    "stale_error",
    "store_differences",
    "store_problem",
    "store_removal",
    "work_dir_path",
    "write_fingerprint",
]

STAGE_LOCK = ".stage.lock"
"""The lock file of a stage's folder: a second process on the folder is refused at once."""
FINGERPRINT_VERSION = 1
"""Version of the stage fingerprints' layout (a change makes old caches differ)."""

_TMP_FILE = re.compile(r"\.[^/]+\.tmp")  # a temporary file of torchrl_opc._io.atomic_write


def read_fingerprint(path: Path) -> dict | None:
    """The fingerprint in ``path``, ``None`` if there is none."""
    if not (path.exists() or path.is_symlink()):
        return None
    if not path.is_file():
        raise ValueError(f"{str(path)!r} is not a file: it cannot be a stage fingerprint.")
    found = read_json(path, "pipeline stage fingerprint")
    if not isinstance(found, dict):
        raise ValueError(
            f"{str(path)!r} (a pipeline stage fingerprint) holds a {type(found).__name__}, "
            "expected a JSON object: it is damaged; pass overwrite=True or use another work_dir."
        )
    return found


def write_fingerprint(path: Path, expected: dict) -> None:
    """Write the stage fingerprint ``expected`` to ``path`` unless it holds it already.

    A rerun of a finished stage writes nothing (its files keep their times).
    """
    with contextlib.suppress(ValueError):  # a damaged one is replaced: the caller decided
        if read_fingerprint(path) == expected:
            return
    write_json_atomic(path, expected)


def fingerprint_problem(path: Path, expected: dict, has_outputs: bool) -> str | None:
    """Why the cache beside fingerprint ``path`` may not be used, or ``None`` if it may.

    It may if its fingerprint is ``expected``, or if there is neither a
    fingerprint nor anything cached (a fresh start).
    """
    try:
        found = read_fingerprint(path)
    except ValueError as error:
        return str(error)
    if found is None:
        if not has_outputs:
            return None
        return (
            f"it has no fingerprint {str(path)!r} (an older torchrl_opc or another program "
            "wrote it), so which arguments it is of is unknown"
        )
    if found == expected:
        return None
    fields = describe_differences(differences(found, expected))
    return f"it was made with other arguments (fingerprint {str(path)!r}: {fields})"


def stale_error(what: str, problem: str) -> ValueError:
    """The refusal of a stage folder whose content ``problem`` says may not be reused."""
    return ValueError(
        f"{what}: {problem}. Use another work_dir, or pass overwrite=True to replace it "
        "(only the files this stage wrote are removed)."
    )


def remove_tree(path: Path, own: set[str], what: str) -> Callable[[], None]:
    """Check that directory ``path`` holds only the files ``own``; return its removal.

    Leftover temporary files of atomic writes count as own. Nothing is removed
    by the check; the returned callable removes the files, then the emptied
    directories.

    Raises:
        ValueError: naming the other files (nothing is removed).
    """
    if not path.is_dir() or path.is_symlink():
        raise ValueError(
            f"{str(path)!r} ({what}) is not a directory; refusing to remove it: "
            "move it away, or use another work_dir."
        )
    links = sorted(p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_symlink())
    if links:
        raise ValueError(
            f"{str(path)!r} ({what}) holds symbolic links ({links[:8]}); refusing to remove "
            "it (removing through them would reach files outside): move it away, or use "
            "another work_dir."
        )
    files = sorted(p.relative_to(path).as_posix() for p in path.rglob("*") if not p.is_dir())
    foreign = [f for f in files if f not in own and not _TMP_FILE.fullmatch(f.split("/")[-1])]
    if foreign:
        raise ValueError(
            f"{str(path)!r} ({what}) also holds files torchrl_opc did not write there "
            f"({foreign[:8]}); refusing to remove it: move them away, or use another work_dir."
        )

    def remove() -> None:
        for name in files:
            (path / name).unlink(missing_ok=True)
        for directory in sorted((p for p in path.rglob("*") if p.is_dir()), reverse=True):
            directory.rmdir()
        path.rmdir()

    return remove


def store_removal(path: Path) -> Callable[[], None]:
    """The removal of the trajectory store ``path`` (its own files only), checked now."""
    meta = None
    if (path / trajectory_store.META_FILE).is_file():
        try:
            meta = read_json(path / trajectory_store.META_FILE, "trajectory store's metadata")
        except ValueError:
            meta = None
    if not isinstance(meta, dict) or meta.get("format") != trajectory_store.FORMAT:
        raise ValueError(
            f"{str(path)!r} is not a trajectory store written by this torchrl_opc (no "
            f"{trajectory_store.FORMAT!r} {trajectory_store.META_FILE}); refusing to remove "
            "it: move it away, or use another work_dir."
        )
    storage = meta.get("storage") if isinstance(meta.get("storage"), dict) else {}
    own = {trajectory_store.META_FILE, trajectory_store.LOCK_FILE}
    for entry in storage.get("keys", []):
        if isinstance(entry, dict) and isinstance(entry.get("key"), list):
            key = [str(part) for part in entry["key"]]
            own.add(f"{trajectory_store.STORAGE_DIR}/{trajectory_store.file_of(key)}")
    remove = remove_tree(path, own, "a trajectory store")

    def locked_remove() -> None:
        with DirectoryLock(path, "removing a stale trajectory store", trajectory_store.LOCK_FILE):
            remove()

    return locked_remove


def dataset_removal(path: Path) -> Callable[[], None]:
    """The removal of the curated dataset ``path`` (its own files only), checked now."""
    CuratedDataset.check_replaceable(path)  # refuses anything but a dataset alone
    return remove_tree(path, set(curated_dataset.OWN_FILES), "a curated dataset")


def file_removal(path: Path, what: str, is_own: Callable[[Path], bool]) -> Callable[[], None]:
    """The removal of file ``path`` if ``is_own`` recognises it, checked now."""
    if path.is_symlink() or not path.is_file() or not is_own(path):
        raise ValueError(
            f"{str(path)!r} is not {what} written by torchrl_opc; refusing to remove it: "
            "move it away, or use another work_dir."
        )
    return lambda: path.unlink(missing_ok=True)


def loads_as(path: Path, keys: set[str]) -> bool:
    """Whether ``path`` reads weights-only as a dict holding ``keys``."""
    try:
        data = safe_torch_load(path, "cached file")
    except ValueError:
        return False
    return isinstance(data, dict) and keys <= set(data)


def is_fingerprint(path: Path) -> bool:
    """Whether ``path`` is a stage fingerprint (a JSON object with a ``"stage"``)."""
    try:
        found = read_json(path, "pipeline stage fingerprint")
    except ValueError:
        return False
    return isinstance(found, dict) and "stage" in found


def store_differences(collector: PolicyPopulationCollector) -> list[tuple]:
    """``(field, found, requested)`` where an existing store is not ``collector``'s collection."""
    meta_file = collector.storage_dir / trajectory_store.META_FILE
    if not meta_file.is_file():
        return []
    meta = read_json(meta_file, "trajectory store's metadata")
    expected = collector.expected_meta()
    found = {key: meta.get(key) for key in expected} if isinstance(meta, dict) else {}
    return differences(found, expected)


def store_problem(diff: list[tuple]) -> str:
    """Why a stage's store is not its collection: ``diff`` of :func:`store_differences`, worded."""
    return f"it holds another collection ({describe_differences(diff)})"


def work_dir_path(work_dir: str | Path, name: str = "work_dir") -> Path:
    """``work_dir`` as a path, refused if it is a file (argument ``name``)."""
    path = Path(work_dir)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{name} {str(path)!r} is a file, expected a directory (or a new path).")
    if path.is_symlink() and not path.exists():
        raise ValueError(
            f"{name} {str(path)!r} is a symbolic link to nowhere (or a loop of links), expected "
            "a directory (or a new path)."
        )
    return path


_STAGE_FINGERPRINTS = {
    "curate": "curated_*.fingerprint.json",
    "compress": "compression.fingerprint.json",
}
"""The fingerprints that mark the work dir of each stage keeping a ``trajectories/`` store."""


def check_own_work_dir(work_dir: Path, stage: str) -> None:
    """Refuse a ``work_dir`` another stage works in: its ``trajectories/`` store is that stage's.

    :func:`~torchrl_opc.pipeline.curate` and :func:`~torchrl_opc.pipeline.compress`
    both keep their store at ``work_dir/trajectories``: one of them replacing it
    (``overwrite=True``) would delete the other's. Stages never remove what
    another stage wrote, so each needs a work dir of its own.

    Raises:
        ValueError: naming the other stage's fingerprint file.
    """
    others = {other: pattern for other, pattern in _STAGE_FINGERPRINTS.items() if other != stage}
    for other, pattern in others.items():
        found = sorted(work_dir.glob(pattern))  # none if work_dir does not exist
        if found:
            raise ValueError(
                f"work_dir {str(work_dir)!r} is {other}'s work dir (it holds {found[0].name}), "
                f"and its trajectories/ store is {other}'s: give {stage} a work dir of its own "
                f"(e.g. {str(work_dir / stage)!r}); nothing was written."
            )
