"""The TorchRL logger an experiment script logs to: CSV by default, wandb from its extra.

wandb is an optional dependency (``pip install -e ".[wandb]"``). Nothing in the
package imports it: TorchRL's ``WandbLogger`` imports it when a script's
``logger.backend`` is ``wandb``, and :func:`check_logger_backend` reports a
missing install before any work starts. Not part of the package's API.
"""

from __future__ import annotations

import importlib.util
import logging
import os
from pathlib import Path

from torchrl.record.loggers import Logger, get_logger

__all__ = ["LOGGER_BACKENDS", "check_logger_backend", "quiet_torchrl_info", "script_logger"]

LOGGER_BACKENDS: dict[str, str | None] = {
    "csv": None,
    "tensorboard": "tensorboard",
    "wandb": "wandb",
    "mlflow": "mlflow",
}
"""The backends a script accepts, each with the module it needs (``None``: none)."""

_INSTALL = {"wandb": 'pip install -e ".[wandb]"'}

_WANDB_DIRS = {"WANDB_CACHE_DIR": "cache", "WANDB_CONFIG_DIR": "config", "WANDB_DATA_DIR": "data"}
"""wandb's folders outside its runs (by default in the home directory), under ``log_dir/wandb``."""


def check_logger_backend(backend: str) -> str:
    """Check a script's ``logger.backend`` (and that its package is installed); return it.

    Args:
        backend: one of :data:`LOGGER_BACKENDS` (``"csv"``, the scripts' default,
            needs nothing beyond the package).

    Returns:
        ``backend``.

    Raises:
        ValueError: if ``backend`` is not one of :data:`LOGGER_BACKENDS`.
        ImportError: if the package ``backend`` needs is not installed (the
            message says how to install it).

    Examples:
        >>> from torchrl_opc._loggers import check_logger_backend
        >>> check_logger_backend("csv")
        'csv'
        >>> check_logger_backend("json")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: logger.backend must be one of ['csv', ...], got 'json'.
    """
    if not isinstance(backend, str) or backend not in LOGGER_BACKENDS:
        raise ValueError(f"logger.backend must be one of {list(LOGGER_BACKENDS)}, got {backend!r}.")
    module = LOGGER_BACKENDS[backend]
    if module is not None and importlib.util.find_spec(module) is None:
        install = _INSTALL.get(backend, f"pip install {module}")
        raise ImportError(
            f"logger.backend={backend!r} needs the {module!r} package, which is not "
            f"installed: {install} (or choose logger.backend=csv)."
        )
    return backend


def script_logger(backend: str, log_dir: str | os.PathLike, name: str) -> Logger:
    """A TorchRL logger of ``backend`` writing under ``log_dir``, for the run ``name``.

    wandb runs are offline, in the project ``torchrl_opc``, silent (wandb's own
    banner and summary lines stay off the script's output), with every file
    under ``log_dir/wandb``: the runs, and wandb's debug logs and caches
    (``WANDB_CACHE_DIR``, ``WANDB_CONFIG_DIR`` and ``WANDB_DATA_DIR``, set for
    this process unless the user set them), so a run leaves nothing in the
    home directory.

    Args:
        backend: see :func:`check_logger_backend`.
        log_dir: the folder the logger writes to.
        name: the experiment (run) name.

    Returns:
        The logger (close it with ``Logger.close`` when the run is done).

    Raises:
        ValueError: if ``backend`` is unknown.
        ImportError: if its package is not installed.

    Examples:
        >>> import tempfile
        >>> from torchrl_opc._loggers import script_logger
        >>> with tempfile.TemporaryDirectory() as log_dir:
        ...     logger = script_logger("csv", log_dir, "run")
        ...     logger.log_scalar("loss", 1.5, step=0)
        ...     type(logger).__name__
        'CSVLogger'
    """
    check_logger_backend(backend)
    wandb_kwargs = {}
    if backend == "wandb":
        import wandb

        own = Path(log_dir) / "wandb"
        for variable, folder in _WANDB_DIRS.items():
            os.environ.setdefault(variable, str(own / folder))
        wandb_kwargs = {
            "offline": True,
            "project": "torchrl_opc",
            "settings": wandb.Settings(silent=True),
        }
    return get_logger(
        backend, logger_name=str(log_dir), experiment_name=name, wandb_kwargs=wandb_kwargs
    )


def quiet_torchrl_info() -> None:
    """Keep TorchRL's INFO lines (e.g. each storage's "Initialized ...") off a script's output.

    For the scripts and tutorials, the entry points: TorchRL logs at INFO by
    default; here its logger is set to WARNING unless the user chose a level
    with TorchRL's own ``RL_LOGGING_LEVEL``. The package itself never changes
    logging.

    Examples:
        >>> import logging, os
        >>> from torchrl_opc._loggers import quiet_torchrl_info
        >>> torchrl_logger = logging.getLogger("torchrl")
        >>> before = torchrl_logger.level
        >>> quiet_torchrl_info()
        >>> torchrl_logger.level >= logging.WARNING or "RL_LOGGING_LEVEL" in os.environ
        True
        >>> torchrl_logger.setLevel(before)
    """
    if "RL_LOGGING_LEVEL" not in os.environ:
        logging.getLogger("torchrl").setLevel(logging.WARNING)
