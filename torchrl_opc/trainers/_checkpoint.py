"""The one-file checkpoint of the package's TorchRL trainers over PGPE.

:class:`CheckpointedTrainer` is a TorchRL :class:`~torchrl.trainers.Trainer`
whose ``save_trainer_file`` is one file holding tensors and plain values, with
its size and SHA-256: written atomically after every batch, read with
``torch.load(weights_only=True)``, checked whole (format, checksum, every entry
the trainer reads, finite values) before anything is loaded, and never written
over a file that is not such a checkpoint.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import ClassVar

from torchrl.trainers import Trainer

from torchrl_opc._checks import find_non_finite, is_count
from torchrl_opc._io import (
    damaged_error,
    is_checked_record,
    names_format,
    pack_checked,
    safe_torch_load,
    torch_save_atomic,
    unpack_checked,
)

__all__ = ["CheckpointedTrainer"]

_REMEDY = "delete it to restart the run (or restore it from a backup)"
_COUNTERS = ("collected_frames", "_last_log", "_last_save", "_optim_count")


class CheckpointedTrainer(Trainer):
    """A TorchRL ``Trainer`` checkpointed to one checked file (see the module's docstring).

    Subclasses set :attr:`CHECKPOINT_FORMAT` (the record's name), call
    :meth:`check_checkpoint_target` on ``save_trainer_file`` before
    ``Trainer.__init__`` and keep its result in ``_written``; their collector
    says what a sound state of its own is (``collector.state_problem(state)``:
    ``None``, or what is expected).
    """

    CHECKPOINT_FORMAT: ClassVar[str]
    CHECKPOINT_VERSION: ClassVar[int] = 1
    _written: tuple[int, int, int] | None = None
    _own_checkpoint: bool = False
    """Whether the checkpoint file is this trainer's: written or resumed by it."""

    @classmethod
    def read_checkpoint(cls, path: Path) -> dict:
        """The trainer state in checkpoint file ``path``, checked (size and SHA-256)."""
        if path.is_dir():
            raise ValueError(
                f"{str(path)!r} is a directory, not a {cls.__name__} checkpoint file (a "
                "torchrl.checkpoint directory of an older torchrl_opc is not read, because "
                "loading it could run code): delete it to restart the run, or pass the file."
            )
        if not path.is_file():
            raise ValueError(f"{str(path)!r} does not exist: there is no checkpoint to resume.")
        what = f"a {cls.__name__} checkpoint"
        record = safe_torch_load(path, f"{cls.__name__} checkpoint")
        state = unpack_checked(
            path, record, cls.CHECKPOINT_FORMAT, cls.CHECKPOINT_VERSION, what, _REMEDY
        )
        if not isinstance(state, dict):
            raise damaged_error(
                path, f"holds a {type(state).__name__}, expected a state dict", what, _REMEDY
            )
        return state

    @classmethod
    def _looks_like_checkpoint(cls, path: Path) -> bool:
        """Whether ``path`` is a ``torch.save`` zip whose record names the checkpoint format.

        Cheap: reads the zip magic bytes and the record's small pickle, not the payload.
        """
        return is_checked_record(path, cls.CHECKPOINT_FORMAT)

    @classmethod
    def check_checkpoint_target(cls, path: Path) -> tuple[int, int, int] | None:
        """Refuse to overwrite ``path`` unless it is absent or a checkpoint of this trainer.

        Returns:
            ``(inode, size, mtime)`` of the checkpoint found, or ``None`` if ``path`` is absent.
        """
        path = Path(path)
        if not (path.exists() or path.is_symlink()):
            return None
        if path.is_symlink() or not path.is_file():
            problem = "it is not a regular file"
        elif not cls._looks_like_checkpoint(path):
            if names_format(path, cls.CHECKPOINT_FORMAT):  # its own, cut or overwritten
                raise damaged_error(
                    path,
                    "cannot be read (truncated or overwritten)",
                    f"the {cls.__name__} checkpoint",
                    "delete it to restart the run, or restore it from a backup",
                )
            problem = f"it has no {cls.CHECKPOINT_FORMAT!r} record"
        else:
            stat = path.stat()
            return stat.st_ino, stat.st_size, stat.st_mtime_ns
        raise ValueError(
            f"save_trainer_file {str(path)!r} exists and is not a {cls.__name__} checkpoint "
            f"({problem}); refusing to overwrite it: choose another path."
        )

    def _save_trainer(self) -> None:
        """Write the trainer's ``state_dict`` to :attr:`save_trainer_file`, atomically.

        The file is checked only if it changed since this trainer checked or wrote it.
        """
        path = Path(self.save_trainer_file)
        try:
            stat = os.lstat(path)
            found = stat.st_ino, stat.st_size, stat.st_mtime_ns
        except FileNotFoundError:
            found = None
        if found is not None and found != self._written:
            self.check_checkpoint_target(path)
        if found is not None and not self._own_checkpoint:
            raise ValueError(
                f"save_trainer_file {str(path)!r} holds a checkpoint of a run this trainer "
                "did not resume (it was there when the trainer was made): call "
                "load_from_file on it to resume that run, or remove it (or choose another "
                "path) to start a new one; it was not overwritten."
            )
        record = pack_checked(self.CHECKPOINT_FORMAT, self.CHECKPOINT_VERSION, self.state_dict())
        path.parent.mkdir(parents=True, exist_ok=True)
        torch_save_atomic(path, record)
        stat = path.stat()
        self._written = (stat.st_ino, stat.st_size, stat.st_mtime_ns)
        self._own_checkpoint = True

    def _check_loadable(self, path: Path, state: dict) -> None:
        """Refuse a state this trainer's ``load_state_dict`` could not load whole.

        Checks every entry it reads (components, counters, hook states) and
        that everything but the loss module is finite;
        the loss module (PGPE) checks its own state, finite weights included,
        before it loads anything, and it is loaded first. The collector's state
        is checked by the collector's own ``state_problem``.
        """
        modules = list(self._modules)
        missing = [
            key for key in ("loss_module", "collector", "state", *modules) if key not in state
        ]
        if missing:
            raise ValueError(
                f"{str(path)!r} does not hold a {type(self).__name__} state (missing "
                f"{missing}): the checkpoint is damaged or of another trainer; nothing was loaded."
            )

        def refuse(problem: str) -> ValueError:
            what = f"a {type(self).__name__} checkpoint"
            return damaged_error(path, problem, what, f"{_REMEDY}; nothing was loaded")

        loss_state = state["loss_module"]
        expected = set(self.loss_module.state_dict())
        if not isinstance(loss_state, Mapping) or set(loss_state) != expected:
            found = sorted(loss_state) if isinstance(loss_state, Mapping) else loss_state
            raise refuse(f"holds loss_module entries {found!r}, expected {sorted(expected)}")
        collector = state["collector"]
        expected_state = self.collector.state_problem(collector)
        if expected_state is not None:
            raise refuse(f"holds collector state {collector!r}, expected {expected_state}")
        counters = state["state"]
        if (
            not isinstance(counters, Mapping)
            or any(key not in counters for key in _COUNTERS)
            or not all(is_count(counters[key]) for key in _COUNTERS if key != "_last_log")
            or not isinstance(counters["_last_log"], Mapping)
            or not all(is_count(value) for value in counters["_last_log"].values())
        ):
            raise refuse(f"holds trainer counters {counters!r}, expected ints >= 0 {_COUNTERS}")
        for key in modules:
            item, item_state = self._modules[key], state[key]
            try:
                if hasattr(item, "check_state_dict"):
                    item.check_state_dict(item_state)
                elif not isinstance(item_state, Mapping):
                    raise ValueError(f"expected a dict, got {type(item_state).__name__}")
            except ValueError as error:
                raise refuse(f"holds a bad {key!r} state ({error})") from None
        found = find_non_finite(
            {key: value for key, value in state.items() if key != "loss_module"}
        )
        if found is not None:
            raise refuse(f"holds NaN or infinite values at {found}")

    def load_from_file(self, file: str | os.PathLike) -> CheckpointedTrainer:
        """Resume from a checkpoint written with ``save_trainer_file``.

        Reads tensors and plain values only, checks the checkpoint's size and
        SHA-256, every entry the trainer reads and finite weights, and loads
        nothing unless all hold.

        Raises:
            ValueError: naming the file, if it is missing, not such a
                checkpoint, damaged, lacks an entry, or holds NaN or infinite
                weights (nothing is loaded).
        """
        path = Path(file)
        state = self.read_checkpoint(path)
        self._check_loadable(path, state)
        try:
            self.load_state_dict(state)  # the loss module first: it checks before loading
        except ValueError as error:
            raise ValueError(f"{str(path)!r}: {error} Nothing was loaded.") from None
        if (
            self.save_trainer_file is not None
            and Path(self.save_trainer_file).resolve() == path.resolve()
        ):
            self._own_checkpoint = True  # resumed: its next checkpoints replace this one
        return self
