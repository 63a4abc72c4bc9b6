"""PGPE driven by TorchRL's :class:`~torchrl.trainers.Trainer` (Sec. 4 item 3, App. E).

* :class:`PGPEPopulationHook`: writes each new generation into the collector's
  :class:`~torchrl_opc.modules.LatentDecoderActor`;
* :class:`PGPEOptimizationStepper`: the trainer's optimization step, one PGPE
  update (:meth:`~torchrl_opc.optim.PGPE.update`) of the
  :class:`~torchrl_opc.objectives.PGPELoss` surrogate;
* :class:`PGPETrainer`: the ``Trainer`` wiring them: one generation per
  collected batch, one optimization step per generation;
* :func:`evaluate_latents`, :func:`latent_warm_start`: the paper's warm start.

:class:`~torchrl_opc.objectives.PGPELoss` and
:func:`~torchrl_opc.objectives.episode_returns` live in
:mod:`torchrl_opc.objectives` and are importable from here too.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.record.loggers import Logger
from torchrl.trainers import OptimizationStepper, Trainer, TrainerHookBase
from tqdm.auto import tqdm

from torchrl_opc._checks import MAX_SEED, check_positive_int, check_seed
from torchrl_opc._progress import ProgressLines, progress_bar
from torchrl_opc.collectors import GenerationCollector, rollout_population
from torchrl_opc.modules.latent_actor import LatentDecoderActor
from torchrl_opc.objectives.pgpe import PGPELoss, episode_returns
from torchrl_opc.optim.pgpe import PGPE
from torchrl_opc.trainers._checkpoint import CheckpointedTrainer

__all__ = [
    "PGPEOptimizationStepper",
    "PGPEPopulationHook",
    "PGPETrainer",
    "evaluate_latents",
    "latent_warm_start",
]

CHECKPOINT_FORMAT = "torchrl_opc.PGPETrainer"
CHECKPOINT_VERSION = 1


class PGPEPopulationHook(TrainerHookBase):
    """Write the next generation ``pgpe.ask()`` into the actor, and seed its episodes.

    Registered at ``setup`` and ``post_steps``: before every collection the
    actor acts with the codes of the coming generation, and the collector's
    env is seeded with ``seed + generation``, so a generation's episodes depend
    only on the seed and the generation (what makes a resumed run exact).

    Args:
        pgpe: the optimizer.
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


class PGPEOptimizationStepper(OptimizationStepper):
    """The optimization step of :class:`PGPETrainer`: one PGPE update per generation.

    TorchRL's mechanism for algorithms whose update is not one optimizer's
    step: the loss module's ``loss_*`` entries (the
    :class:`~torchrl_opc.objectives.PGPELoss` surrogate) go to
    :meth:`PGPE.update <torchrl_opc.optim.PGPE.update>`, which steps the
    center's Adam and the capped stdev, decays both learning rates and ends
    the generation. Stateless: the optimizers' states live in the loss
    module's ``pgpe`` (saved once, in its ``state_dict``).

    Args:
        pgpe: the optimizer the loss module trains.
    """

    def __init__(self, pgpe: PGPE) -> None:
        if not isinstance(pgpe, PGPE):
            raise TypeError(f"pgpe must be a PGPE, got {type(pgpe).__name__}.")
        self.pgpe = pgpe

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        """Compute the loss on ``sub_batch`` and apply one PGPE update; the detached outputs."""
        losses = trainer.compute_loss(sub_batch)
        self.pgpe.update(sum(value for key, value in losses.items() if key.startswith("loss")))
        return losses.detach()


class PGPETrainer(CheckpointedTrainer):
    """PGPE in a latent (or parameter) space, driven by TorchRL's ``Trainer``.

    Each collected batch is one generation: the
    :class:`~torchrl_opc.collectors.GenerationCollector` runs ``actor`` (a
    :class:`~torchrl_opc.modules.LatentDecoderActor` holding the generation's
    ``popsize`` codes) for one episode in each of the ``popsize *
    episodes_per_solution`` slots of ``env``; :class:`PGPELoss` turns the
    returns into the surrogate loss; :class:`PGPEOptimizationStepper` (TorchRL's
    ``OptimizationStepper``: the trainer has no ``optimizer`` of its own) applies
    the whole PGPE update, center and stdev; :class:`PGPEPopulationHook` writes
    the next generation into the actor. The run ends when the collector has
    yielded its ``generations`` batches: ``total_frames`` is no bound (the
    number of valid env steps is not known in advance).

    The env steps are TorchRL's frame count: the collector marks the valid
    steps under ``("collector", "mask")``, so :attr:`collected_frames` counts
    the env steps of the evaluated episodes, checkpointed with the trainer.
    Logging goes through the ``logger`` (CSV, or wandb offline) at every
    generation, with :attr:`collected_frames` as step: the loss outputs,
    ``optim_steps`` and ``env_steps`` (:attr:`collected_frames`). The progress
    bar counts generations. With ``save_trainer_file`` the
    trainer's ``state_dict`` is checkpointed to that one file after every
    generation (atomically: the previous checkpoint stays whole until the new
    one replaces it); :meth:`load_from_file` then resumes it exactly. The file
    holds tensors and plain values only, with its size and SHA-256: loading
    reads it with ``torch.load(weights_only=True)``, checks both, and refuses
    NaN or infinite weights. An existing ``save_trainer_file`` is never
    overwritten unless this trainer resumed from it (:meth:`load_from_file`).

    Args:
        pgpe: the optimizer (its ``dim`` is the actor's ``latent_dim``).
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
        progress_bar: show a tqdm bar of the generations (on a terminal; else a plain
            progress line every 30 s).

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
        >>> pgpe.generation, trainer.collected_frames  # 2 generations x 4 slots x 20 steps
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
            checked = self.check_checkpoint_target(save_trainer_file)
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
            total_frames=math.inf,  # no bound: the collector's generations end the run
            frame_skip=1,
            optim_steps_per_batch=1,
            loss_module=loss,
            optimization_stepper=PGPEOptimizationStepper(pgpe),
            logger=logger,
            progress_bar=False,  # TorchRL's bar counts frames: the generations' bar below
            save_trainer_file=save_trainer_file,
            save_trainer_interval=1,  # every generation
            log_interval=0,  # every generation
        )
        self.pgpe = pgpe
        self.actor = actor
        self.generations = generations
        PGPEPopulationHook(pgpe, actor, collector, seed).register(self)
        self.register_op("pre_steps_log", self._log_env_steps)
        self._bar: tqdm | ProgressLines | None = None
        if progress_bar:
            self.register_op("setup", self._open_bar)
            self.register_op("post_steps_log", self._advance_bar)
            self.register_op("shutdown", self._close_bar)
        # (inode, size, mtime) of the checkpoint file we checked or wrote last
        self._written: tuple[int, int, int] | None = checked

    CHECKPOINT_FORMAT = CHECKPOINT_FORMAT
    CHECKPOINT_VERSION = CHECKPOINT_VERSION

    def _log_env_steps(self, batch: TensorDictBase) -> dict:
        """The ``env_steps`` log entry: the valid env steps so far (the paper's Fig. 3 x-axis)."""
        return {"env_steps": self.collected_frames}

    def _open_bar(self) -> None:
        self._bar = progress_bar(
            "pgpe", self.generations, unit="generations", initial=self.pgpe.generation
        )

    def _advance_bar(self, batch: TensorDictBase) -> None:
        fitness = self.loss_module.fitness(batch)[0]
        self._bar.set_postfix(
            fitness_mean=f"{fitness.mean().item():.4g}", env_steps=self.collected_frames
        )
        self._bar.update()

    def _close_bar(self) -> None:
        self._bar.close()


def evaluate_latents(
    actor: LatentDecoderActor, env: EnvBase, latent: torch.Tensor, max_steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Return and length of one episode of each code ``[S, latent_dim]``, in an env of ``S`` slots.

    Args:
        actor: the actor (its codes are replaced by ``latent``).
        env: a batched env with ``S`` slots (the rewards of the task to score).
        latent: ``[S, latent_dim]`` codes.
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
    (the paper uses 40, 56, 80 codes for latent_dim = 3, 5, 8), evaluates each for one
    episode, and returns the best: PGPE then starts from it.

    Args:
        actor: the actor of the decoder.
        env: a batched env; its number of slots is the number of codes.
        encoded: ``[D, latent_dim]`` codes of the training dataset.
        max_steps: the env's horizon.
        generator: random generator of the draw.

    Returns:
        ``(best_code [latent_dim], codes [S, latent_dim], returns [S], env_steps)``, ``env_steps``
        the steps of the evaluated episodes.
    """
    low, high = encoded.min(0).values, encoded.max(0).values
    num_codes = env.batch_size.numel()
    codes = low + (high - low) * torch.rand(num_codes, encoded.shape[1], generator=generator)
    returns, lengths = evaluate_latents(actor, env, codes, max_steps)
    return codes[returns.argmax()], codes, returns, int(lengths.sum())
