"""Input checks shared across the package."""

from __future__ import annotations

import math
import numbers
import operator
import os

import torch

__all__ = [
    "MAX_SEED",
    "available_memory",
    "check_memory_request",
    "check_finite_float",
    "check_positive_int",
    "check_bool",
    "check_seed",
    "find_non_finite",
    "non_finite_rows",
]

MAX_SEED = 2**63 - 1
"""Largest seed accepted: seeds are non-negative int64 (what ``torch.Generator`` takes)."""


def is_count(value: object, minimum: int = 0) -> bool:
    """Whether ``value`` is an ``int >= minimum`` (bools are not)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= minimum


def check_positive_int(name: str, value: object) -> int:
    """Return ``value`` if it is an ``int >= 1`` (not a bool), else raise a ``ValueError``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}.")
    return value


def check_bool(name: str, value: object) -> bool:
    """Return ``value`` if it is a ``bool``, else raise a ``TypeError`` naming its type."""
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be a bool, got {type(value).__name__}.")
    return value


def check_seed(name: str, value: object) -> int:
    """Return ``value`` as an ``int`` if it is a seed in ``[0, 2**63 - 1]``, else raise.

    Python and NumPy integers are accepted; bools, floats, strings and
    out-of-range integers raise a ``ValueError`` naming ``name``.

    Examples:
        >>> from torchrl_opc._checks import check_seed
        >>> check_seed("seed", 3)
        3
        >>> check_seed("seed", -1)
        Traceback (most recent call last):
        ...
        ValueError: seed must be an int in [0, 2**63 - 1], got -1.
    """
    message = f"{name} must be an int in [0, 2**63 - 1], got {value!r}."
    if isinstance(value, bool):
        raise ValueError(message)
    try:
        seed = operator.index(value)
    except TypeError:
        raise ValueError(message) from None
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(message)
    return int(seed)


def check_finite_float(
    name: str, value: object, *, positive: bool = False, non_negative: bool = False
) -> float:
    """Return ``value`` as a ``float`` if it is a finite real number in the asked range.

    The range: ``> 0`` with ``positive``, ``>= 0`` with ``non_negative``. Bools,
    strings and other non-numbers raise a ``ValueError`` naming ``name``, as do NaN,
    infinities and values outside the range.
    """
    expected = (
        "a finite number > 0"
        if positive
        else "a finite number >= 0"
        if non_negative
        else "a finite number"
    )
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be {expected}, got {value!r}.")
    number = float(value)
    if not math.isfinite(number) or (positive and number <= 0) or (non_negative and number < 0):
        raise ValueError(f"{name} must be {expected}, got {value!r}.")
    return number


def find_non_finite(value: object, path: str = "") -> str | None:
    """The path of the first NaN or infinite float in a nested state, or ``None``.

    Walks dicts, lists and tuples; checks Python floats and floating-point
    tensors (a ``state_dict`` of modules, optimizers and schedulers).

    Examples:
        >>> import torch
        >>> from torchrl_opc._checks import find_non_finite
        >>> find_non_finite({"a": [1.0, torch.tensor([0.0, float("nan")])]})
        "['a'][1]"
        >>> find_non_finite({"a": 1.0}) is None
        True
    """
    if isinstance(value, torch.Tensor):
        if (value.is_floating_point() or value.is_complex()) and not torch.isfinite(value).all():
            return path or "<root>"
        return None
    if isinstance(value, float):
        return None if math.isfinite(value) else (path or "<root>")
    if isinstance(value, dict):
        items = value.items()
    elif isinstance(value, (list, tuple)):
        items = enumerate(value)
    else:
        return None
    for key, item in items:
        found = find_non_finite(item, f"{path}[{key!r}]")
        if found is not None:
            return found
    return None


def non_finite_rows(values: torch.Tensor) -> torch.Tensor:
    """Indices of the rows (first dim) of ``values`` holding a NaN or infinite value.

    Examples:
        >>> non_finite_rows(torch.tensor([[0.0, 1.0], [float("nan"), 0.0]])).tolist()
        [1]
    """
    return (~torch.isfinite(values).reshape(len(values), -1).all(-1)).nonzero().flatten()


def available_memory(device: torch.device | None = None) -> int | None:
    """Bytes of memory available now on ``device`` (the CPU's: Linux), ``None`` if unknown."""
    device = torch.device("cpu") if device is None else device
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    if device.type != "cpu":
        return None
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        return None


def check_memory_request(name: str, value: object, num_bytes: int, what: str) -> None:
    """Refuse, before allocating, a request whose memory exceeds what the machine has now.

    Args:
        name: the argument that sets the size (named in the error).
        value: its value.
        num_bytes: a lower bound of the bytes the request allocates.
        what: what is allocated (e.g. ``"the population's parameters"``).

    Raises:
        ValueError: if ``num_bytes`` exceeds the available memory.

    Examples:
        >>> check_memory_request("num_policies", 10, 400, "parameters")  # fits: no error
        >>> check_memory_request("n", 10**15, 4 * 10**15, "parameters")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: n=1000000000000000 asks for ...
    """
    available = available_memory()
    if available is not None and num_bytes > available:
        raise ValueError(
            f"{name}={value!r} asks for {what} of at least {num_bytes / 2**30:,.1f} GiB, and "
            f"{available / 2**30:,.1f} GiB are available: lower {name}."
        )
