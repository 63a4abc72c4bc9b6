"""Progress that a log file can read: tqdm's bars on a terminal, plain lines elsewhere.

Written to a file, a tqdm bar is one line of carriage returns (a compression
run's was 101 KB) that says nothing until it ends; there :func:`progress_bar`
gives a :class:`ProgressLines` instead, which prints a plain line at a steady
interval (stage, done / total, elapsed, ETA). Both go to stderr, where tqdm
draws, and both say what they count. Not part of the package's API.
"""

from __future__ import annotations

import math
import sys
import time

from tqdm.auto import tqdm

__all__ = ["ProgressLines", "interactive", "progress_bar", "trainer_progress"]

LINE_INTERVAL = 30.0
"""Seconds between two progress lines without a terminal."""


def interactive() -> bool:
    """Whether progress bars can be drawn: stderr is a terminal, or this is a notebook kernel."""
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty and isatty()) or "ipykernel" in sys.modules


def _clock(seconds: float) -> str:
    """``h:mm:ss`` (or ``m:ss``) of ``seconds``; ``?`` when unknown."""
    if not math.isfinite(seconds):
        return "?"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class ProgressLines:
    """Plain progress lines at a steady interval, where no bar can be drawn (output to a file).

    The part of tqdm's interface the package uses (``update``, ``set_postfix``,
    ``n``, ``close``, a context manager), so it stands in for a bar. A line is
    printed to stderr when ``interval`` seconds passed since the last one, and
    when the count reaches ``total``.

    Examples:
        >>> import sys
        >>> from torchrl_opc._progress import ProgressLines
        >>> sys.stderr = sys.stdout  # to show the lines here
        >>> with ProgressLines("compression", 4, unit="iterations", interval=0.0) as lines:
        ...     lines.update(2)
        ...     lines.set_postfix(loss=1.5)
        ...     lines.update(2)  # doctest: +ELLIPSIS
        [compression] 2 / 4 iterations, 0:00 elapsed, ETA 0:00
        [compression] 4 / 4 iterations, 0:00 elapsed, ETA 0:00, loss=1.5
        >>> sys.stderr = sys.__stderr__
    """

    def __init__(
        self,
        label: str,
        total: int,
        *,
        unit: str,
        done: int = 0,
        interval: float = LINE_INTERVAL,
        enabled: bool = True,
    ) -> None:
        self.label, self.total, self.unit, self.interval = label, total, unit, interval
        self.enabled = enabled
        self.n = self._start_done = done
        self._postfix = ""
        self._start = self._last = time.monotonic()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more; print a line if ``interval`` seconds passed (or at the end)."""
        self.n += n
        now = time.monotonic()
        if not self.enabled or (now - self._last < self.interval and self.n < self.total):
            return
        self._last = now
        elapsed, progressed = now - self._start, self.n - self._start_done
        eta = elapsed / progressed * (self.total - self.n) if progressed > 0 else math.inf
        sys.stdout.flush()  # what the stage printed comes first in a log of both streams
        print(
            f"[{self.label}] {self.n:,} / {self.total:,} {self.unit}, {_clock(elapsed)} elapsed, "
            f"ETA {_clock(eta)}{self._postfix}",
            file=sys.stderr,
            flush=True,
        )

    def set_postfix(self, **values) -> None:
        """Values to append to the next lines (as tqdm's postfix)."""
        self._postfix = "".join(f", {key}={value}" for key, value in values.items())

    def close(self) -> None:
        """Nothing to close: every line is complete (tqdm's interface)."""

    def __enter__(self) -> ProgressLines:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def progress_bar(
    label: str, total: int, *, unit: str, initial: int = 0, enabled: bool = True
) -> tqdm | ProgressLines:
    """A bar labelled ``label`` counting ``unit`` on a terminal, :class:`ProgressLines` elsewhere.

    Args:
        label: what is in progress (the bar's description, the lines' prefix).
        total: the count at the end.
        unit: what is counted (plural: ``"policies"``, ``"iterations"``).
        initial: the count already done (a resumed run).
        enabled: ``False``: no bar and no lines.

    Examples:
        >>> from torchrl_opc._progress import progress_bar
        >>> with progress_bar("pgpe", 3, unit="generations", enabled=False) as bar:
        ...     bar.update(3)
        >>> bar.n
        3
    """
    if interactive():
        return tqdm(total=total, initial=initial, desc=label, unit=unit, disable=not enabled)
    return ProgressLines(label, total, unit=unit, done=initial, enabled=enabled)


def trainer_progress(trainer, label: str, *, unit: str, enabled: bool = True) -> None:
    """Progress of a TorchRL ``Trainer`` over its frames, with or without a terminal.

    On a terminal the trainer draws its own bar (build it with
    ``progress_bar=enabled and interactive()``): this labels it with ``label`` and
    ``unit`` (TorchRL's has neither) and closes it when the trainer shuts down
    (TorchRL leaves it open, and the next line printed would be glued to it).
    Without one, :class:`ProgressLines` count the trainer's ``collected_frames``
    after every batch.

    Args:
        trainer: a ``torchrl.trainers.Trainer``, before ``train()``.
        label: what the trainer does (``"compression"``, ``"sac hopper"``).
        unit: what its frames are (``"iterations"``, ``"env steps"``).
        enabled: ``False``: no lines (a bar is the trainer's ``progress_bar``).
    """
    lines: list[ProgressLines] = []

    def setup() -> None:
        bar = getattr(trainer, "_pbar", None)
        if bar is not None:
            bar.set_description(label)
            bar.unit = unit
        elif enabled and not interactive():
            lines.append(
                ProgressLines(label, trainer.total_frames, unit=unit, done=trainer.collected_frames)
            )

    def count() -> None:
        for line in lines:
            line.update(trainer.collected_frames - line.n)

    def close() -> None:
        bar = getattr(trainer, "_pbar", None)
        if bar is not None:
            bar.close()
        lines.clear()

    trainer.register_op("setup", setup)
    trainer.register_op("post_steps", count)
    trainer.register_op("shutdown", close)
