"""Comparing what a run was made with to what is asked now: one way, worded alike everywhere.

Checkpoints, trajectory stores and stage folders record the settings and input
digests that determine their content (a fingerprint, a nested dict of plain
values); before reuse, :func:`differences` lists the fields that differ, and
:func:`describe_differences` words them for the refusal.
"""

from __future__ import annotations

__all__ = ["FOUND_REQUESTED", "describe_differences", "differences"]


def differences(found: object, expected: object, prefix: str = "") -> list[tuple]:
    """``(field, found, expected)`` of every differing leaf of two nested dicts.

    Examples:
        >>> differences({"a": 1, "b": {"c": 2}}, {"a": 1, "b": {"c": 3}})
        [('b.c', 2, 3)]
    """
    if isinstance(found, dict) and isinstance(expected, dict):
        out = []
        for key in sorted(set(found) | set(expected), key=str):
            name = f"{prefix}.{key}" if prefix else str(key)
            out += differences(found.get(key), expected.get(key), name)
        return out
    return [] if found == expected else [(prefix or "<root>", found, expected)]


FOUND_REQUESTED = "{field}: found {found!r}, requested {expected!r}"
"""The default wording of one differing field."""


def describe_differences(diff: list[tuple], template: str = FOUND_REQUESTED) -> str:
    """The fields of :func:`differences`, each worded by ``template``, joined by ``"; "``.

    Args:
        diff: ``(field, found, expected)`` tuples.
        template: a :meth:`str.format` template of ``field``, ``found`` and ``expected``.

    Examples:
        >>> describe_differences([("seed", 0, 1)])
        'seed: found 0, requested 1'
        >>> describe_differences([("seed", 0, 1)], "{field}={found!r} in the checkpoint")
        'seed=0 in the checkpoint'
    """
    return "; ".join(
        template.format(field=field, found=found, expected=expected)
        for field, found, expected in diff
    )
