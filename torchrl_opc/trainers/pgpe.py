"""PGPE driven by TorchRL's :class:`~torchrl.trainers.Trainer` (Sec. 4 item 3, App. E).

* :func:`episode_returns`: the return of each env slot's episode in a
  generation batch;
* :class:`PGPELoss`: a ``LossModule`` whose surrogate loss has the PGPE update
  as its gradient;
* :class:`PGPEPopulationHook`: writes each new generation into the collector's
  :class:`~torchrl_opc.modules.LatentDecoderActor`;
* :class:`PGPETrainer`: the ``Trainer`` wiring them: one generation per
  collected batch, one optimisation step per generation;
* :func:`evaluate_latents`, :func:`latent_warm_start`: the paper's warm start.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule
from torchrl.record.loggers import Logger
from torchrl.trainers import Trainer, TrainerHookBase
from torchrl.trainers.trainers import DefaultOptimizationStepper

from torchrl_opc._checks import MAX_SEED, check_positive_int, check_seed, find_non_finite
from torchrl_opc._io import (
    damaged_error,
    pack_checked,
    safe_torch_load,
    torch_save_atomic,
    unpack_checked,
)
from torchrl_opc.collectors import GenerationCollector, rollout_population
from torchrl_opc.modules.latent_actor import LatentDecoderActor
from torchrl_opc.optim.pgpe import PGPE

__all__ = [
    "EpisodeStepsLog",
    "PGPELoss",
    "PGPEPopulationHook",
    "PGPETrainer",
    "episode_returns",
    "evaluate_latents",
    "latent_warm_start",
]

CHECKPOINT_FORMAT = "torchrl_opc.PGPETrainer"
CHECKPOINT_VERSION = 1
_WHAT = "a PGPETrainer checkpoint"
_REMEDY = "delete it to restart the run (or restore it from a backup)"
_ZIP_MAGIC = b"PK\x03\x04"  # torch.save's zip archive
_MAX_RECORD_PICKLE = 1 << 16  # the record's pickle (its payload is stored beside it)
_COUNTERS = ("collected_frames", "_last_log", "_last_save", "_optim_count")


def _is_count(value: object) -> bool:
    """Whether ``value`` is an ``int >= 0`` (bools are not)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def episode_returns(
    batch: TensorDictBase,
    reward_key: NestedKey = ("next", "reward"),
    mask_key: NestedKey = "mask",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Return and length of each env slot's episode in a ``[slots, T]`` generation batch.

    Args:
        batch: one episode per slot, as :class:`~torchrl_opc.collectors.GenerationCollector`
            and :func:`~torchrl_opc.collectors.rollout_population` return it.
        reward_key: per-step rewards ``[slots, T, 1]``.
        mask_key: valid steps ``[slots, T]``.

    Returns:
        ``(returns [slots], lengths [slots])``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.trainers import episode_returns
        >>> mask = torch.tensor([[1, 1, 0, 0], [1, 1, 1, 1]], dtype=torch.bool)
        >>> batch = TensorDict(
        ...     {("next", "reward"): torch.ones(2, 4, 1), "mask": mask}, batch_size=[2, 4]
        ... )
        >>> episode_returns(batch)
        (tensor([2., 4.]), tensor([2, 4]))
    """
    if batch.batch_dims != 2:
        raise ValueError(f"batch must have batch size [slots, T], got {list(batch.batch_size)}.")
    mask = batch.get(mask_key)
    reward = batch.get(reward_key).reshape(*batch.batch_size)
    return (reward * mask).sum(1), mask.sum(1)


class PGPELoss(LossModule):
    """The PGPE update as a TorchRL loss: ``loss_pgpe``'s gradient is minus eq. 4's ascent step.

    Reads a batch of ``popsize * episodes_per_solution`` env slots (slot ``j``
    evaluates solution ``j // episodes_per_solution`` of the last ``pgpe.ask()``),
    takes each solution's fitness as the mean return of its slots' episodes,
    and returns :meth:`PGPE.surrogate_loss` of it.

    Args:
        pgpe: the optimiser whose ``center`` and ``stdev`` this loss trains.

    Keyword Args:
        episodes_per_solution: env slots per solution.

    Input keys (configurable with :meth:`set_keys`): ``reward`` and ``mask``
    (``("next", "reward")`` and the valid steps ``"mask"``).

    Output entries: ``loss_pgpe``, and the detached diagnostics ``fitness_mean``,
    ``fitness_max``, ``stdev_mean`` and ``episode_steps`` (env steps of the
    evaluated episodes).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.optim import PGPE
        >>> from torchrl_opc.trainers import PGPELoss
        >>> pgpe = PGPE(2, 4, seed=0)
        >>> _ = pgpe.ask()
        >>> mask = torch.ones(4, 5, dtype=torch.bool)
        >>> batch = TensorDict({("next", "reward"): torch.randn(4, 5, 1), "mask": mask}, [4, 5])
        >>> out = PGPELoss(pgpe)(batch)
        >>> out["loss_pgpe"].backward()
        >>> pgpe.center.grad.shape, int(out["episode_steps"])
        (torch.Size([2]), 20)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            reward: per-step rewards of the collected batch.
            mask: valid steps of each slot's episode.
        """

        reward: NestedKey = ("next", "reward")
        mask: NestedKey = "mask"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, pgpe: PGPE, *, episodes_per_solution: int = 1) -> None:
        super().__init__()
        if not isinstance(pgpe, PGPE):
            raise TypeError(f"pgpe must be a PGPE, got {type(pgpe).__name__}.")
        self.pgpe = pgpe
        self.episodes_per_solution = check_positive_int(
            "episodes_per_solution", episodes_per_solution
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def fitness(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Each solution's fitness ``[popsize]`` and the batch's episode lengths ``[slots]``."""
        slots = self.pgpe.popsize * self.episodes_per_solution
        if tensordict.batch_dims != 2 or tensordict.shape[0] != slots:
            raise ValueError(
                f"the batch must be [popsize * episodes_per_solution = {slots}, T], "
                f"got {list(tensordict.batch_size)}."
            )
        returns, lengths = episode_returns(
            tensordict, self.tensor_keys.reward, self.tensor_keys.mask
        )
        return returns.view(self.pgpe.popsize, self.episodes_per_solution).mean(1), lengths

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The surrogate loss of one generation's batch."""
        fitness, lengths = self.fitness(tensordict)
        return TensorDict(
            {
                "loss_pgpe": self.pgpe.surrogate_loss(fitness),
                "fitness_mean": fitness.mean().detach(),
                "fitness_max": fitness.max().detach(),
                "stdev_mean": self.pgpe.stdev.detach().mean(),
                "episode_steps": lengths.sum(),
            },
            batch_size=[],
        )


class PGPEPopulationHook(TrainerHookBase):
    """Write the next generation ``pgpe.ask()`` into the actor, and seed its episodes.

    Registered at ``setup`` and ``post_steps``: before every collection the
    actor acts with the codes of the coming generation, and the collector's
    env is seeded with ``seed + generation``, so a generation's episodes depend
    only on the seed and the generation (what makes a resumed run exact).

    Args:
        pgpe: the optimiser.
        actor: the collector's policy.
        collector: the collector (its ``set_seed`` seeds the env).
        seed: base seed of the episodes.
    """

    def __init__(
        self, pgpe: PGPE, actor: LatentDecoderActor, collector: GenerationCollector, seed: int
    ) -> None:
        self.pgpe = pgpe
        self.actor = actor
        self.collector = collector
        self.seed = seed

    def __call__(self) -> None:
        """Set the actor's codes to the coming generation and seed its episodes."""
        self.actor.set_latent(self.pgpe.ask())
        self.collector.set_seed(self.seed + self.pgpe.generation)

    def state_dict(self) -> dict:
        """Stateless: PGPE's state lives in the loss module."""
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        """Nothing to restore (see :meth:`state_dict`)."""

    @staticmethod
    def check_state_dict(state_dict: object) -> None:
        """Refuse anything but the (empty) dict :meth:`state_dict` returns."""
        if not isinstance(state_dict, Mapping):
            raise ValueError(f"a PGPEPopulationHook state must be a dict, got {state_dict!r}.")

    def register(self, trainer: Trainer, name: str = "pgpe_population") -> None:
        """Run at ``setup`` and ``post_steps`` of ``trainer``."""
        trainer.register_op("setup", self)
        trainer.register_op("post_steps", self)
        trainer.register_module(name, self)


class EpisodeStepsLog(TrainerHookBase):
    """Log ``env_steps``, the env steps of the evaluated episodes so far.

    The x-axis of the paper's learning curves (Fig. 3).
    """

    def __init__(self) -> None:
        self.env_steps = 0

    def __call__(self, batch: TensorDictBase) -> dict:
        """Add the batch's first-episode steps; returns the log entry."""
        self.env_steps += int(episode_returns(batch)[1].sum())
        return {"env_steps": self.env_steps, "log_pbar": True}

    def state_dict(self) -> dict:
        """The step count."""
        return {"env_steps": self.env_steps}

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore the step count."""
        self.check_state_dict(state_dict)
        self.env_steps = int(state_dict["env_steps"])

    @staticmethod
    def check_state_dict(state_dict: object) -> None:
        """Refuse a state that is not ``{"env_steps": int >= 0}``."""
        if not isinstance(state_dict, Mapping) or not _is_count(state_dict.get("env_steps")):
            raise ValueError(
                f"an EpisodeStepsLog state must be {{'env_steps': int >= 0}}, got {state_dict!r}."
            )

    def register(self, trainer: Trainer, name: str = "episode_steps_log") -> None:
        """Run at ``pre_steps_log`` of ``trainer``."""
        trainer.register_op("pre_steps_log", self)
        trainer.register_module(name, self)


class PGPETrainer(Trainer):
    """PGPE in a latent (or parameter) space, driven by TorchRL's ``Trainer``.

    Each collected batch is one generation: the
    :class:`~torchrl_opc.collectors.GenerationCollector` runs ``actor`` (a
    :class:`~torchrl_opc.modules.LatentDecoderActor` holding the generation's
    ``popsize`` codes) for one episode in each of the ``popsize *
    episodes_per_solution`` slots of ``env``; :class:`PGPELoss` turns the
    returns into the surrogate loss; the trainer's optimiser is the PGPE
    centre's ``torch.optim.Adam``; a ``post_optim`` op
    (:meth:`PGPE.finish_generation`) steps the stdev; :class:`PGPEPopulationHook`
    writes the next generation into the actor.

    Logging goes through the ``logger`` (CSV, or wandb offline) at every
    generation, with the valid env steps so far as step: the loss outputs and
    ``env_steps`` (:class:`EpisodeStepsLog`). With ``save_trainer_file`` the
    trainer's ``state_dict`` is checkpointed to that one file after every
    generation (atomically: the previous checkpoint stays whole until the new
    one replaces it); :meth:`load_from_file` then resumes it exactly. The file
    holds tensors and plain values only, with its size and SHA-256: loading
    reads it with ``torch.load(weights_only=True)``, checks both, and refuses
    NaN or infinite weights. An existing ``save_trainer_file`` that is not such
    a checkpoint is never overwritten.

    Args:
        pgpe: the optimiser (its ``dim`` is the actor's latent size).
        actor: the policy of the collector.
        env: a batched env of ``popsize * episodes_per_solution`` slots.
        generations: generations to run.
        max_steps: the env's episode limit.

    Keyword Args:
        episodes_per_solution: env slots per solution.
        logger: a TorchRL logger, or ``None``.
        save_trainer_file: checkpoint file, or ``None``.
        seed: base seed of the episodes (generation ``g`` is seeded ``seed + g``),
            an int with ``seed + generations <= 2**63 - 1``.
        progress_bar: show TorchRL's tqdm bar (in valid env steps, out of the
            ``generations * slots * max_steps`` most a run can take).

    Examples:
        >>> import torch
        >>> from torchrl_opc.envs import make_env
        >>> from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicySpec
        >>> from torchrl_opc.optim import PGPE
        >>> from torchrl_opc.trainers import PGPETrainer
        >>> spec = PolicySpec.for_env("mountain_car")
        >>> ae = PolicyAutoencoder(spec.num_params, latent_dim=2)
        >>> pgpe = PGPE(2, 4, seed=0)
        >>> trainer = PGPETrainer(
        ...     pgpe,
        ...     LatentDecoderActor(ae, spec),
        ...     make_env("mountain_car", "standard", num_envs=4),
        ...     generations=2,
        ...     max_steps=20,
        ...     progress_bar=False,
        ... )
        >>> trainer.train()
        >>> pgpe.generation, trainer.episode_steps.env_steps
        (2, 160)
    """

    def __init__(
        self,
        pgpe: PGPE,
        actor: LatentDecoderActor,
        env: EnvBase,
        generations: int,
        max_steps: int,
        *,
        episodes_per_solution: int = 1,
        logger: Logger | None = None,
        save_trainer_file: str | os.PathLike | None = None,
        seed: int = 0,
        progress_bar: bool = True,
    ) -> None:
        seed = check_seed("seed", seed)
        if seed + check_positive_int("generations", generations) > MAX_SEED:
            raise ValueError(
                f"seed + generations must be <= 2**63 - 1 (generation g is seeded seed + g), "
                f"got seed={seed} and generations={generations}."
            )
        checked = None
        if save_trainer_file is not None:
            save_trainer_file = Path(save_trainer_file)
            checked = self._check_checkpoint_target(save_trainer_file)
        loss = PGPELoss(pgpe, episodes_per_solution=episodes_per_solution)
        slots = pgpe.popsize * episodes_per_solution
        if env.batch_size.numel() != slots:
            raise ValueError(
                f"env must have popsize * episodes_per_solution = {slots} slots, "
                f"got batch size {list(env.batch_size)}."
            )
        collector = GenerationCollector(env, actor, max_steps=max_steps, generations=generations)
        super().__init__(
            collector=collector,
            total_frames=generations * slots * max_steps,  # at most; counts valid steps
            frame_skip=1,
            optim_steps_per_batch=1,
            loss_module=loss,
            optimizer=pgpe.center_optimizer,
            optimization_stepper=DefaultOptimizationStepper(),
            logger=logger,
            clip_grad_norm=False,
            progress_bar=progress_bar,
            save_trainer_file=save_trainer_file,
            save_trainer_interval=1,  # every generation
            log_interval=0,  # every generation
        )
        self.pgpe = pgpe
        self.actor = actor
        self.register_op("post_optim", pgpe.finish_generation)
        PGPEPopulationHook(pgpe, actor, collector, seed).register(self)
        self.episode_steps = EpisodeStepsLog()
        self.episode_steps.register(self)
        # (inode, size, mtime) of the checkpoint file we checked or wrote last
        self._written: tuple[int, int, int] | None = checked

    @staticmethod
    def _read_checkpoint(path: Path) -> dict:
        """The trainer state in checkpoint file ``path``, checked (size and SHA-256)."""
        if path.is_dir():
            raise ValueError(
                f"{str(path)!r} is a directory, not a PGPETrainer checkpoint file (a "
                "torchrl.checkpoint directory of an older torchrl_opc is not read, because "
                "loading it could run code): delete it to restart the run, or pass the file."
            )
        if not path.is_file():
            raise ValueError(f"{str(path)!r} does not exist: there is no checkpoint to resume.")
        record = safe_torch_load(path, "PGPETrainer checkpoint")
        state = unpack_checked(path, record, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, _WHAT, _REMEDY)
        if not isinstance(state, dict):
            raise damaged_error(
                path, f"holds a {type(state).__name__}, expected a state dict", _WHAT, _REMEDY
            )
        return state

    @staticmethod
    def _looks_like_checkpoint(path: Path) -> bool:
        """Whether ``path`` is a ``torch.save`` zip whose record names the checkpoint format.

        Cheap: reads the zip magic bytes and the record's small pickle, not the payload.
        """
        try:
            with open(path, "rb") as file:
                if file.read(len(_ZIP_MAGIC)) != _ZIP_MAGIC:
                    return False
            with zipfile.ZipFile(path) as archive:
                records = [i for i in archive.infolist() if i.filename.endswith("/data.pkl")]
                if len(records) != 1 or records[0].file_size > _MAX_RECORD_PICKLE:
                    return False
                return CHECKPOINT_FORMAT.encode() in archive.read(records[0])
        except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile, EOFError):
            return False

    @classmethod
    def _check_checkpoint_target(cls, path: Path) -> tuple[int, int, int] | None:
        """Refuse to overwrite ``path`` unless it is absent or a PGPETrainer checkpoint.

        Returns:
            ``(inode, size, mtime)`` of the checkpoint found, or ``None`` if ``path`` is absent.
        """
        path = Path(path)
        if not (path.exists() or path.is_symlink()):
            return None
        if path.is_symlink() or not path.is_file():
            problem = "it is not a regular file"
        elif not cls._looks_like_checkpoint(path):
            problem = f"it has no {CHECKPOINT_FORMAT!r} record"
        else:
            stat = path.stat()
            return stat.st_ino, stat.st_size, stat.st_mtime_ns
        raise ValueError(
            f"save_trainer_file {str(path)!r} exists and is not a PGPETrainer checkpoint "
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
            self._check_checkpoint_target(path)
        record = pack_checked(CHECKPOINT_FORMAT, CHECKPOINT_VERSION, self.state_dict())
        path.parent.mkdir(parents=True, exist_ok=True)
        torch_save_atomic(path, record)
        stat = path.stat()
        self._written = (stat.st_ino, stat.st_size, stat.st_mtime_ns)

    def _check_loadable(self, path: Path, state: dict) -> None:
        """Refuse a state this trainer's ``load_state_dict`` could not load whole.

        Checks every entry it reads (components, counters, hook states, the
        optimiser's groups) and that everything but the loss module is finite;
        the loss module (PGPE) checks its own state, finite weights included,
        before it loads anything, and it is loaded first.
        """
        modules = [key for key in self._modules if key != "optimizer"]
        missing = [
            key for key in ("loss_module", "collector", "state", *modules) if key not in state
        ]
        if missing:
            raise ValueError(
                f"{str(path)!r} does not hold a PGPETrainer state (missing {missing}): the "
                "checkpoint is damaged or of another trainer; nothing was loaded."
            )

        def refuse(problem: str) -> ValueError:
            return damaged_error(path, problem, _WHAT, f"{_REMEDY}; nothing was loaded")

        loss_state = state["loss_module"]
        expected = set(self.loss_module.state_dict())
        if not isinstance(loss_state, Mapping) or set(loss_state) != expected:
            found = sorted(loss_state) if isinstance(loss_state, Mapping) else loss_state
            raise refuse(f"holds loss_module entries {found!r}, expected {sorted(expected)}")
        collector = state["collector"]
        if not isinstance(collector, Mapping) or not _is_count(collector.get("generation")):
            raise refuse(f"holds collector state {collector!r}, expected {{'generation': int}}")
        counters = state["state"]
        if (
            not isinstance(counters, Mapping)
            or any(key not in counters for key in _COUNTERS)
            or not all(_is_count(counters[key]) for key in _COUNTERS if key != "_last_log")
            or not isinstance(counters["_last_log"], Mapping)
            or not all(_is_count(value) for value in counters["_last_log"].values())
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
        optimizer, optimizer_state = self._checkpoint_optimizer(), state.get("optimizer")
        if optimizer is not None and optimizer_state:
            groups = (
                optimizer_state.get("param_groups")
                if isinstance(optimizer_state, Mapping)
                else None
            )
            if (
                not isinstance(optimizer_state, Mapping)
                or not isinstance(optimizer_state.get("state"), Mapping)
                or not isinstance(groups, list)
                or len(groups) != len(optimizer.param_groups)
                or any(
                    not isinstance(saved, Mapping)
                    or not isinstance(saved.get("params"), list)
                    or len(saved["params"]) != len(group["params"])
                    for saved, group in zip(groups, optimizer.param_groups, strict=False)
                )
            ):
                raise refuse("holds an optimizer state that does not fit the PGPE centre's Adam")
        found = find_non_finite(
            {key: value for key, value in state.items() if key != "loss_module"}
        )
        if found is not None:
            raise refuse(f"holds NaN or infinite values at {found}")

    def load_from_file(self, file: str | os.PathLike) -> PGPETrainer:
        """Resume from a checkpoint written with ``save_trainer_file``.

        Reads tensors and plain values only, checks the checkpoint's size and
        SHA-256, every entry the trainer reads and finite weights, and loads
        nothing unless all hold.

        Raises:
            ValueError: naming the file, if it is missing, not a PGPETrainer
                checkpoint, damaged, lacks an entry, or holds NaN or infinite
                weights (nothing is loaded).
        """
        path = Path(file)
        state = self._read_checkpoint(path)
        self._check_loadable(path, state)
        try:
            self.load_state_dict(state)  # the loss module first: it checks before loading
        except ValueError as error:
            raise ValueError(f"{str(path)!r}: {error} Nothing was loaded.") from None
        return self


def evaluate_latents(
    actor: LatentDecoderActor, env: EnvBase, latent: torch.Tensor, max_steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Return and length of one episode of each code ``[S, k]``, in an env of ``S`` slots.

    Args:
        actor: the actor (its codes are replaced by ``latent``).
        env: a batched env with ``S`` slots (the rewards of the task to score).
        latent: ``[S, k]`` codes.
        max_steps: the env's episode limit.

    Returns:
        ``(returns [S], lengths [S])``.
    """
    actor.set_latent(latent)
    return episode_returns(rollout_population(env, actor.population, max_steps, keep_reward=True))


def latent_warm_start(
    actor: LatentDecoderActor,
    env: EnvBase,
    encoded: torch.Tensor,
    max_steps: int,
    *,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """The paper's latent warm start (Sec. 4 item 3, App. E): the best of random codes.

    Draws one code per env slot uniformly in the box the encoded dataset covers
    (the paper uses 40, 56, 80 codes for k = 3, 5, 8), evaluates each for one
    episode, and returns the best: PGPE then starts from it.

    Args:
        actor: the actor of the decoder.
        env: a batched env; its number of slots is the number of codes.
        encoded: ``[D, k]`` codes of the training dataset.
        max_steps: the env's horizon.
        generator: random generator of the draw.

    Returns:
        ``(best_code [k], codes [S, k], returns [S], env_steps)``, ``env_steps``
        the steps of the evaluated episodes.
    """
    low, high = encoded.min(0).values, encoded.max(0).values
    num_codes = env.batch_size.numel()
    codes = low + (high - low) * torch.rand(num_codes, encoded.shape[1], generator=generator)
    returns, lengths = evaluate_latents(actor, env, codes, max_steps)
    return codes[returns.argmax()], codes, returns, int(lengths.sum())
