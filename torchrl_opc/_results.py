"""Where the experiment scripts write tables and figures: committed results only by their own run.

The scripts under ``sota-implementations/`` commit their tables and figures
in a ``results/`` folder beside them. A run of another configuration (fewer
policies, one env, other settings) must not write over them: its results go
to a folder of its own. Not part of the package's API.
"""

from __future__ import annotations

import calendar
import csv
import functools
import json
import os
import platform
import subprocess
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import torch

from torchrl_opc._io import DirectoryLock, LockedError, read_json, sha256_bytes, write_json_atomic

__all__ = [
    "NEUTRAL_OVERRIDES",
    "RECORD_DIGEST",
    "RunRecords",
    "choose_results_dir",
    "format_value",
    "is_committed_configuration",
    "json_tree",
    "made_with",
    "markdown_table",
    "read_record",
    "record_digest",
    "run_locked",
    "stop_reason",
    "stop_time",
    "write_csv",
]

NEUTRAL_OVERRIDES = ("paths.", "torch_threads", "refresh_results")
"""Override prefixes that do not change what a run computes (where it keeps files, threads)."""


def is_committed_configuration(
    overrides: Iterable[str], neutral: Iterable[str] = NEUTRAL_OVERRIDES
) -> bool:
    """Whether a run with these command-line ``overrides`` is the committed configuration.

    It is if every override (hydra's ``key=value``, ``+key=value``,
    ``~key``) starts with one of the ``neutral`` prefixes.

    Examples:
        >>> from torchrl_opc._results import is_committed_configuration
        >>> is_committed_configuration(["paths.work_dir=/tmp/w", "torch_threads=1"])
        True
        >>> is_committed_configuration(["paths.work_dir=/tmp/w", "envs=[reacher]"])
        False
    """
    neutral = tuple(neutral)
    return all(override.lstrip("+~").startswith(neutral) for override in overrides)


def stop_time(stop_at: str | None) -> float | None:
    """A session's end, ``stop_at`` ("YYYY-MM-DD HH:MM", UTC), as seconds since the epoch.

    Examples:
        >>> from torchrl_opc._results import stop_time
        >>> stop_time("1970-01-02 00:00"), stop_time(None)
        (86400.0, None)
    """
    if stop_at is None:
        return None
    try:
        return float(calendar.timegm(time.strptime(str(stop_at), "%Y-%m-%d %H:%M")))
    except ValueError:
        raise ValueError(f"stop_at must be 'YYYY-MM-DD HH:MM' (UTC), got {stop_at!r}.") from None


def stop_reason(deadline: float | None, expected_seconds: Callable[[], float]) -> str | None:
    """Why a run must not start before ``deadline`` (or ``None``).

    ``deadline`` is in seconds since the epoch (:func:`stop_time`; ``None``: no
    end). ``expected_seconds`` estimates the run's time; it is called only with a
    deadline, since estimates read the run records. A run is expected to take its
    whole time: a session on a new machine loses what an unfinished run kept on
    disk, resumable or not.

    Examples:
        >>> import time
        >>> from torchrl_opc._results import stop_reason
        >>> stop_reason(time.time() + 3600, lambda: 600) is None
        True
        >>> stop_reason(time.time() + 3600, lambda: 7200)
        '60 min left, ~120 min needed'
        >>> stop_reason(None, lambda: 1 / 0) is None  # no end: nothing estimated
        True
    """
    if deadline is None:
        return None
    left, expected = deadline - time.time(), expected_seconds()
    if left > expected:
        return None
    return f"{max(left, 0) / 60:.0f} min left, ~{expected / 60:.0f} min needed"


def run_locked(
    folder: Path, purpose: str, missing: Callable[[], bool], work: Callable[[], None]
) -> str | None:
    """Run one unit of a driver's work under its folder's lock, if it is still missing.

    Processes that share a driver's runs (two workers on one machine) each take a
    unit's lock before its work: the first does it, the others leave it. ``missing``
    is asked again once the lock is held (another process may have finished the
    unit since it was last asked). A :class:`~torchrl_opc._io.LockedError` from the
    lock or from inside ``work`` (e.g. a trajectory store another process is
    collecting) leaves the unit to that process.

    Args:
        folder: the unit's working folder; made if absent, its lock file in it.
        purpose: what the work does, named in the message another process gets.
        missing: whether the unit still has to be done (its record is absent).
        work: the unit's work.

    Returns:
        ``None`` if the unit is done (by ``work`` or before), else why it was left:
        the :class:`~torchrl_opc._io.LockedError`'s message.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_opc._io import DirectoryLock
        >>> from torchrl_opc._results import run_locked
        >>> done = []
        >>> with tempfile.TemporaryDirectory() as path:
        ...     unit = Path(path) / "unit"
        ...     first = run_locked(unit, "testing", lambda: not done, lambda: done.append(1))
        ...     with DirectoryLock(unit, "testing elsewhere"):
        ...         second = run_locked(unit, "testing", lambda: True, lambda: done.append(2))
        >>> first is None, done, "locked" in second
        (True, [1], True)
    """
    folder.mkdir(parents=True, exist_ok=True)
    try:
        with DirectoryLock(folder, purpose):
            if missing():
                work()
    except LockedError as error:
        return str(error)
    return None


def choose_results_dir(
    overrides: Iterable[str],
    *,
    explicit: str | os.PathLike | None,
    committed: str | os.PathLike,
    elsewhere: str | os.PathLike,
    neutral: Iterable[str] = NEUTRAL_OVERRIDES,
    complete: bool = True,
    refresh: bool = False,
) -> Path:
    """The folder a script's tables and figures go to.

    The committed ``results/`` only when asked for (``refresh_results=true``,
    ``refresh``) at the committed configuration: a plain run of a script, a
    newcomer's first one included, never rewrites tracked files.

    Args:
        overrides: the run's command-line overrides.
        explicit: ``paths.results_dir`` when set: used as given.
        committed: the committed ``results/`` folder, for a refresh of the
            committed configuration (see :func:`is_committed_configuration`).
        elsewhere: where any other run's results go (e.g. ``<work_dir>/results``).
        neutral: the override prefixes that keep the committed configuration.
        complete: whether the run covers its whole configuration (a report of
            some of its runs only is never written over the committed one).
        refresh: the script's ``refresh_results``: write the committed folder.

    Raises:
        ValueError: if ``refresh`` is asked for by a run of another configuration.

    Examples:
        >>> from torchrl_opc._results import choose_results_dir
        >>> dirs = dict(explicit=None, committed="results", elsewhere="runs/results")
        >>> str(choose_results_dir(["paths.work_dir=runs"], **dirs))
        'runs/results'
        >>> str(choose_results_dir(["paths.work_dir=runs"], **dirs, refresh=True))
        'results'
        >>> str(choose_results_dir(["seeds=[0]"], **dirs))
        'runs/results'
    """
    if explicit:
        return Path(explicit)
    committed_configuration = is_committed_configuration(overrides, neutral)
    if refresh and not committed_configuration:
        changed = [o for o in overrides if not o.lstrip("+~").startswith(tuple(neutral))]
        raise ValueError(
            f"refresh_results=true writes the committed results/, which hold the committed "
            f"configuration's numbers only, and this run changes it ({changed}): drop those "
            "overrides, or refresh_results."
        )
    if refresh and complete:
        return Path(committed)
    return Path(elsewhere)  # a plain run, or another configuration, never touches results/


def format_value(value: object) -> str:
    """A table cell: floats to 4 significant digits, anything else as ``str``.

    Examples:
        >>> format_value(3.14159), format_value(7)
        ('3.142', '7')
    """
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def write_csv(rows: list[dict], path: Path) -> None:
    """``rows`` as a CSV file: the union of their keys as columns, cells by :func:`format_value`."""
    fields = list(dict.fromkeys(key for row in rows for key in row))
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=fields, restval="")
        writer.writeheader()
        writer.writerows({key: format_value(value) for key, value in row.items()} for row in rows)


def markdown_table(header: list[str], lines: list[list[str]]) -> str:
    """A Markdown table of ``header`` and the rows of cells ``lines``.

    Examples:
        >>> print(markdown_table(["a", "b"], [["1", "2"]]), end="")
        | a | b |
        |---|---|
        | 1 | 2 |
    """
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(cells) + " |" for cells in lines]
    return "\n".join(out) + "\n"


@functools.cache
def made_with() -> dict:
    """The code and machine a run record was made with.

    Read once, when the process first asks: a commit made while it runs is not
    the code it runs.
    """
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = bool(
            subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                check=True,
            ).stdout.strip()
        )
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown", False
    return {
        "commit": commit + ("-dirty" if dirty else ""),
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
    }


def json_tree(tree: Any) -> Any:
    """A nested dict with tensors as (nested) lists of floats: what JSON holds."""
    if isinstance(tree, dict):
        return {key: json_tree(value) for key, value in tree.items()}
    if isinstance(tree, torch.Tensor):
        return tree.tolist()
    return tree


RECORD_DIGEST = "sha256"
"""The field of a run record holding :func:`record_digest` of the rest of it."""


def record_digest(record: dict) -> str:
    """SHA-256 of ``record`` without its :data:`RECORD_DIGEST` field, as canonical JSON.

    Canonical: sorted keys, no spaces, ASCII, no NaN, so the digest does not
    depend on how the file is indented (the records stay indented, one value a
    line, for git diffs).

    Examples:
        >>> from torchrl_opc._results import record_digest
        >>> digest = record_digest({"b": 1, "a": [0.5]})
        >>> digest == record_digest({"a": [0.5], "b": 1, "sha256": "x"})
        True
    """
    body = {key: value for key, value in record.items() if key != RECORD_DIGEST}
    text = json.dumps(
        body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )
    return sha256_bytes(text.encode())


def read_record(path: Path, what: str) -> dict:
    """A run record written by :meth:`RunRecords.write`, checked against its digest.

    Raises:
        ValueError: naming the file, if it is not a JSON object or its
            :data:`RECORD_DIGEST` is missing or does not match its content (an
            edited or damaged record: the tables are rebuilt from the records).
    """
    record = read_json(path, what)
    if not isinstance(record, dict) or not isinstance(record.get(RECORD_DIGEST), str):
        raise ValueError(
            f"{str(path)!r} ({what}) has no {RECORD_DIGEST!r} of its content: it was not written "
            "by a run (or its digest was deleted); restore it (git checkout) or delete it to "
            "run that run again."
        )
    if record[RECORD_DIGEST] != record_digest(record):
        raise ValueError(
            f"{str(path)!r} ({what}) does not match its {RECORD_DIGEST!r}: it was edited or "
            "damaged since its run wrote it; restore it (git checkout) or delete it to run that "
            "run again."
        )
    return record


class RunRecords:
    """An experiment's small per-run records of one env: ``<root>/<env>/<kind>/<name>.json``.

    Each finished run writes one (atomically, with :func:`made_with` and the
    date); a driver skips the runs whose record exists and rebuilds its tables
    and figures from the records alone, so they can be committed as they finish.

    Args:
        root: the records folder (``results/records`` for the committed configuration).
        env_name: the env.
        experiment: its name in error messages (e.g. ``"Q3"``).
    """

    def __init__(self, root: Path, env_name: str, experiment: str) -> None:
        self.root = Path(root) / env_name
        self.experiment = experiment

    def path(self, kind: str, name: str) -> Path:
        """Where the record ``name`` of ``kind`` is."""
        return self.root / kind / f"{name}.json"

    def has(self, kind: str, name: str) -> bool:
        """Whether the record exists."""
        return self.path(kind, name).is_file()

    def write(self, kind: str, name: str, record: dict) -> None:
        """Write ``record`` (JSON-ready) with ``made_with`` added."""
        path = self.path(kind, name)
        path.parent.mkdir(parents=True, exist_ok=True)
        made = {**made_with(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
        record = {**record, "made_with": made}
        write_json_atomic(path, {**record, RECORD_DIGEST: record_digest(record)})
        print(f"record {path}")

    def read(self, kind: str, name: str) -> dict:
        """The record ``name`` of ``kind``."""
        return read_record(self.path(kind, name), f"a {self.experiment} {kind} record")

    def read_all(self, kind: str) -> Iterator[dict]:
        """Every record of ``kind``, by name."""
        for path in sorted((self.root / kind).glob("*.json")):
            yield read_record(path, f"a {self.experiment} {kind} record")
