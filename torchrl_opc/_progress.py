"""Progress that a log file can read: tqdm's bars only on a terminal or in a notebook.

Written to a file, a tqdm bar is one line of carriage returns (a compression
run's was 101 KB); there the bars are off and :class:`ProgressLines` prints a
plain line at a steady interval instead (stage, done / total, elapsed, ETA).
Not part of the package's API.
"""

from __future__ import annotations

import math
import sys
import time

from tqdm.auto import tqdm

__all__ = ["ProgressLines", "close_bar_at_shutdown", "interactive", "terminal_bar"]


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


def _clock(seconds: float) -> str:
    """``h:mm:ss`` (or ``m:ss``) of ``seconds``; ``?`` when unknown."""
    if not math.isfinite(seconds):
        return "?"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class ProgressLines:
    """Plain progress lines at a steady interval, where no bar can be drawn (output to a file).

    Examples:
        >>> from torchrl_opc._progress import ProgressLines
        >>> lines = ProgressLines("compression", 4, unit="iterations", interval=0.0)
        >>> lines.enabled = True  # as without a terminal
        >>> lines.update(2)  # doctest: +ELLIPSIS
        [compression] 2 / 4 iterations, 0:00 elapsed, ETA 0:00
    """

    def __init__(
        self,
        label: str,
        total: int,
        *,
        unit: str,
        done: int = 0,
        interval: float = 30.0,
        enabled: bool = True,
    ) -> None:
        self.label, self.total, self.unit, self.interval = label, total, unit, interval
        self.enabled = enabled and not interactive()
        self._start_done = done
        self._start = self._last = time.monotonic()

    def update(self, done: int) -> None:
        """Print a line if ``interval`` seconds passed since the last one (or at the end)."""
        now = time.monotonic()
        if not self.enabled or (now - self._last < self.interval and done < self.total):
            return
        self._last = now
        elapsed, progressed = now - self._start, done - self._start_done
        eta = elapsed / progressed * (self.total - done) if progressed > 0 else math.inf
        print(
            f"[{self.label}] {done:,} / {self.total:,} {self.unit}, {_clock(elapsed)} elapsed, "
            f"ETA {_clock(eta)}",
            flush=True,
        )
