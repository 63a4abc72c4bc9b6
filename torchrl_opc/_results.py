"""Where the experiment scripts write tables and figures: committed results only by their own run.

The scripts under ``sota-implementations/`` commit their tables and figures
in a ``results/`` folder beside them. A run of another configuration (fewer
policies, one env, other settings) must not write over them: its results go
to a folder of its own. Not part of the package's API.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Iterable
from pathlib import Path

__all__ = [
    "NEUTRAL_OVERRIDES",
    "choose_results_dir",
    "format_value",
    "is_committed_configuration",
    "markdown_table",
    "write_csv",
]

NEUTRAL_OVERRIDES = ("paths.", "torch_threads")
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


def choose_results_dir(
    overrides: Iterable[str],
    *,
    explicit: str | os.PathLike | None,
    committed: str | os.PathLike,
    elsewhere: str | os.PathLike,
    neutral: Iterable[str] = NEUTRAL_OVERRIDES,
    complete: bool = True,
) -> Path:
    """The folder a script's tables and figures go to.

    Args:
        overrides: the run's command-line overrides.
        explicit: ``paths.results_dir`` when set: used as given.
        committed: the committed ``results/`` folder, for the committed
            configuration (see :func:`is_committed_configuration`).
        elsewhere: where any other configuration's results go (e.g.
            ``<work_dir>/results``).
        neutral: the override prefixes that keep the committed configuration.
        complete: whether the run covers its whole configuration (a report of
            some of its runs only is never written over the committed one).

    Examples:
        >>> from torchrl_opc._results import choose_results_dir
        >>> dirs = dict(explicit=None, committed="results", elsewhere="runs/results")
        >>> str(choose_results_dir(["seeds=[0]"], **dirs))
        'runs/results'
        >>> str(choose_results_dir(["paths.work_dir=runs"], **dirs))
        'results'
    """
    if explicit:
        return Path(explicit)
    if complete and is_committed_configuration(overrides, neutral):
        return Path(committed)
    return Path(elsewhere)  # a run of another configuration never touches results/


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
