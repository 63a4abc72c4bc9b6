"""Progress bars that a log file can read: tqdm's bars only on a terminal or in a notebook.

Written to a file, a tqdm bar is one line of carriage returns (a compression
run's was 101 KB); there the bars are off and the scripts' summary lines tell
what happened. Not part of the package's API.
"""

from __future__ import annotations

import sys

from tqdm.auto import tqdm

__all__ = ["close_bar_at_shutdown", "interactive", "terminal_bar"]


def interactive() -> bool:
    """Whether progress bars can be drawn: stderr is a terminal, or this is a notebook kernel."""
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty and isatty()) or "ipykernel" in sys.modules


def terminal_bar(*, enabled: bool = True, **kwargs) -> tqdm:
    """A ``tqdm.auto`` bar, disabled unless ``enabled`` and :func:`interactive`.

    Examples:
        >>> from torchrl_opc._progress import terminal_bar
        >>> with terminal_bar(total=3, enabled=False) as bar:
        ...     bar.update(3)
        >>> bar.disable
        True
    """
    return tqdm(disable=not (enabled and interactive()), **kwargs)


def close_bar_at_shutdown(trainer) -> None:
    """Close a TorchRL ``Trainer``'s own bar when it shuts down (TorchRL leaves it open).

    An open bar has no newline: the next line printed would be glued to it.
    """

    def close() -> None:
        bar = getattr(trainer, "_pbar", None)
        if bar is not None:
            bar.close()

    trainer.register_op("shutdown", close)
