"""Alg. 1 (App. D): training a policy autoencoder on mini-batches of policies.

* :func:`coverage_iterations`: the paper's stopping rule, the number of
  mini-batches after which every policy has been drawn with a given probability;
* :class:`CompressionTrainer`: Alg. 1 on TorchRL's :class:`~torchrl.trainers.Trainer`:
  uniform mini-batches from a TorchRL replay buffer, the neighbor search at
  ``batch_process``, ``I`` inner gradient steps per batch
  (``optim_steps_per_batch``), TorchRL logging, checkpoints that resume.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterator
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.collectors import BaseCollector
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.objectives import LossModule
from torchrl.record.loggers import Logger
from torchrl.trainers import DefaultOptimizationStepper, Trainer

from torchrl_opc._checks import check_finite_float, check_positive_int, find_non_finite, is_count
from torchrl_opc._fingerprints import describe_differences, differences
from torchrl_opc._io import load_checked, save_checked, sha256_bytes, tensor_digest
from torchrl_opc._progress import interactive, trainer_progress
from torchrl_opc.data.policy_dataset import DistinctPrioritizedSampler, DistinctRandomSampler

__all__ = ["CompressionTrainer", "coverage_iterations"]

_LOSS_HYPERPARAMETERS = (
    "k",
    "action_std",
    "bandwidth",
    "particle_stride",
    "likelihood_stride",
    "self_normalized",
    "length_normalized",
    "per_policy_weight",
)
"""Attributes of a loss module recorded in a checkpoint's fingerprint, where present."""

_UNRECORDED_DEFAULTS = {"per_policy_weight": 0.0}
"""Hyperparameters recorded only when set: the fingerprints written before them still match."""

POLICIES_KEY = "policies"
CHECKPOINT_FORMAT = "torchrl_opc.CompressionTrainer"
CHECKPOINT_VERSION = 1
_WHAT = "a CompressionTrainer checkpoint"
_REMEDY = "delete it to train from the start (or restore it from a backup)"
"""Where the mini-batch sits in each batch :class:`CompressionTrainer`'s loop collects."""


def coverage_iterations(num_policies: int, batch_size: int, coverage: float = 0.99) -> int:
    """Mini-batches after which each policy has been drawn with probability ``>= coverage``.

    App. E: "the total number of training iterations is computed to ensure that
    each policy in the dataset is sampled at least once with probability greater
    than 0.99". A uniform mini-batch of ``P`` out of ``D`` policies holds a given
    policy with probability ``P / D``, so after ``n`` batches it has been drawn
    with probability ``1 - (1 - P / D)^n``; the smallest ``n`` reaching
    ``coverage`` is ``ceil(log(1 - coverage) / log(1 - P / D))``.

    Args:
        num_policies: dataset size ``D``.
        batch_size: policies per mini-batch ``P`` (at most ``D``).
        coverage: the required probability, in ``(0, 1)``.

    Returns:
        The number of mini-batches (1 when ``P == D``).

    Examples:
        >>> from torchrl_opc.trainers import coverage_iterations
        >>> coverage_iterations(2500, 5)  # the paper's 5 % of 50,000 policies, P = 5
        2301
        >>> 1 - (1 - 5 / 2500) ** 2301 >= 0.99 > 1 - (1 - 5 / 2500) ** 2300
        True
    """
    check_positive_int("num_policies", num_policies)
    check_positive_int("batch_size", batch_size)
    if batch_size > num_policies:
        raise ValueError(
            f"batch_size must not exceed num_policies={num_policies}, got {batch_size}."
        )
    if not isinstance(coverage, float | int) or not 0 < coverage < 1:
        raise ValueError(f"coverage must be a probability in (0, 1), got {coverage!r}.")
    if batch_size == num_policies:
        return 1
    return math.ceil(math.log(1 - coverage) / math.log1p(-batch_size / num_policies))


TRAJECTORIES_FIELD = "dataset_trajectories_sha256"
"""The fingerprint's digest of what the policies' trajectories hold (absent in older ones)."""


def _trajectories_digest(dataset: TensorDictBase, params_key: object) -> str:
    """SHA-256 of every entry of ``dataset`` but the parameters: names, dtypes, shapes, bytes."""
    entries = sorted(
        (str(key), value)
        for key, value in dataset.items(include_nested=True, leaves_only=True)
        if key != params_key and isinstance(value, torch.Tensor)
    )
    return sha256_bytes(
        "".join(
            f"{key}|{value.dtype}|{list(value.shape)}|{tensor_digest(value)}|"
            for key, value in entries
        ).encode()
    )


def _flatten(values: TensorDictBase, prefix: str | None = None) -> dict[str, float]:
    """Scalars of a (nested) ``TensorDict`` as ``{"prefix/key/subkey": float}``."""
    flat = values.flatten_keys("/")
    return {
        (f"{prefix}/{key}" if prefix else key): float(value)
        for key, value in flat.items()
        if value.numel() == 1
    }


@contextlib.contextmanager
def _deterministic_algorithms():
    """Run torch's deterministic kernels inside, restoring the caller's setting after.

    With two CPU threads the accumulating backward of indexing with repeated
    indices (the neighbor gathers of eq. 1) sums in a varying order, and runs
    with the same seed drifted apart by ~1e-5 per step, which training
    amplified; the deterministic kernels were not slower here.
    """
    enabled = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(enabled, warn_only=warn_only)


class _MiniBatchCollector(BaseCollector):
    """The data source of :class:`CompressionTrainer`: one mini-batch per iteration.

    Yields ``replay_buffer.sample()`` (``[P]`` policies) under
    :data:`POLICIES_KEY` of a batch of size ``[]``, without end: the trainer
    stops at its ``total_frames``. TorchRL's ``Trainer`` counts the
    ``("collector", "mask")`` valid steps of a batch as its frames, else its
    items; the mini-batch's trajectories carry that mask, so wrapped as one
    item it counts one frame per mini-batch and ``collected_frames`` is the
    number of mini-batches drawn. The mini-batch is drawn here, once per
    iteration, and not at ``process_optim_batch`` as TorchRL's
    ``ReplayBufferTrainer`` draws one per optimization step: Alg. 1's ``I``
    inner steps train on one mini-batch, whose neighbor search
    (``batch_process``: the loss's ``prepare``) they share. Its state is the
    draws' generator, saved by the trainer.
    """

    def __init__(self, replay_buffer: TensorDictReplayBuffer, generator: torch.Generator) -> None:
        super().__init__()
        self.replay_buffer = replay_buffer
        self.generator = generator
        self.init_random_frames = 0

    def iterator(self) -> Iterator[TensorDictBase]:
        """Yield mini-batches (the trainer stops at its ``total_frames``)."""
        while True:
            yield TensorDict({POLICIES_KEY: self.replay_buffer.sample()}, batch_size=[])

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Seed the mini-batch draws."""
        self.generator.manual_seed(seed)
        return seed

    def state_dict(self) -> OrderedDict:
        """Stateless: the trainer's state holds the sampling generator."""
        return OrderedDict()

    def load_state_dict(self, state_dict: OrderedDict) -> None:
        """Nothing to restore (see :meth:`state_dict`)."""

    def shutdown(
        self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True
    ) -> None:
        """Nothing to release."""


def _mini_batch(batch: TensorDictBase) -> TensorDictBase:
    """``process_optim_batch``: the ``[P]`` mini-batch each inner step trains on."""
    return batch.get(POLICIES_KEY)


class _InnerStepper(DefaultOptimizationStepper):
    """One inner gradient step of Alg. 1: TorchRL's default step, refusing non-finite values.

    TorchRL's :class:`~torchrl.trainers.DefaultOptimizationStepper` (the sum of
    the ``loss*`` entries, backward, the trainer's ``clip_norm``, the
    optimizer's step), under torch's deterministic algorithms; a non-finite
    loss or parameter stops the training (the last checkpoint is kept). With a
    prioritized sampler, the priorities the loss wrote into the mini-batch
    update the replay buffer after every step (TorchRL's steppers own the
    priority update), so each policy keeps the one of its last step. The
    float outputs of the iteration's steps are kept for their mean.
    """

    def __init__(self) -> None:
        super().__init__()
        self.outputs: list[TensorDict] = []

    def step(self, trainer: CompressionTrainer, sub_batch: TensorDictBase) -> TensorDictBase:
        """Run one gradient step on ``sub_batch``; the detached loss outputs."""
        inner = len(self.outputs)
        with _deterministic_algorithms():
            out = super().step(trainer, sub_batch)
        losses = {k: v for k, v in out.items() if k.startswith("loss")}
        if not all(bool(torch.isfinite(v).all()) for v in losses.values()):
            terms = {k: v.item() for k, v in losses.items()}
            trainer._diverged(inner, f"the loss is not finite ({terms})")
        found = find_non_finite(dict(trainer.loss_module.named_parameters()))
        if found is not None:
            trainer._diverged(inner, f"the gradient step made parameter {found} non-finite")
        if isinstance(trainer.sampler, DistinctPrioritizedSampler):  # each policy's last loss
            priority = sub_batch.get(trainer.loss_module.tensor_keys.priority)
            trainer.replay_buffer.update_priority(sub_batch.get("index"), priority)
        out = out.exclude("grad_norm").float()
        self.outputs.append(out)
        return out.clone()  # the trainer averages into the first step's outputs in place

    def iteration_mean(self) -> TensorDict:
        """The mean of this iteration's step outputs; starts the next iteration."""
        mean = torch.stack(self.outputs).mean(0)
        self.outputs = []
        return mean


class CompressionTrainer(Trainer):
    """Latent behavior compression, Alg. 1 of the paper (App. D).

    The loop is TorchRL's :class:`~torchrl.trainers.Trainer`'s. Each collected
    batch is one iteration: a mini-batch of ``batch_size`` distinct policies
    drawn uniformly (or by priority, below), independently of the other iterations (a TorchRL replay
    buffer with :class:`DistinctRandomSampler` over a
    :class:`~torchrl.data.TensorStorage` that wraps the dataset without a
    copy), collected as one item (batch size ``[]``, the ``[P]`` mini-batch
    under :data:`POLICIES_KEY`), so TorchRL's :attr:`collected_frames` counts
    the iterations rather than the trajectories' valid steps. At
    ``batch_process`` the loss precomputes what does not depend on the
    autoencoder (``loss_module.prepare(mini_batch)`` when the loss has it: the
    neighbor search of :class:`~torchrl_opc.objectives.OccupancyKLLoss`),
    then ``optim_steps_per_batch = inner_steps`` gradient steps run on the
    mini-batch (``process_optim_batch`` takes it out; an
    ``OptimizationStepper`` steps); the loss, and so the importance weights, is
    re-evaluated at every step. Training stops after ``iterations``
    mini-batches, by default :func:`coverage_iterations` (the paper's rule:
    every policy drawn with probability ``>= 0.99``).

    The optimized quantity is the sum of the loss's ``loss_*`` entries, as in
    TorchRL; the other entries are averaged over each logging window and
    logged through the trainer (``post_steps_log``) to ``logger`` (any
    :class:`torchrl.record.loggers.Logger`: CSV, or wandb offline) with the
    iteration as step. The progress bar is TorchRL's, in iterations.

    Diagnostics: with ``eval_batch`` (a fixed held-out mini-batch, e.g. policies
    not in ``dataset``), every logged point adds the loss outputs on it
    (``eval/...``, no gradient); with ``yardstick`` (a callable of the
    autoencoder, e.g. :class:`~torchrl_opc.evaluation.CompressionYardstick`),
    every ``yardstick_interval`` iterations add its rollout results
    (``yardstick/...``: the occupancy KLs of the reconstructed policies'
    rollouts, and their return errors), kept in :attr:`yardstick_history`.
    Compression is judged by the yardstick, not by the loss value.

    With ``sampler=DistinctPrioritizedSampler(len(dataset), alpha, beta)``,
    mini-batches are drawn by how badly each policy is reconstructed instead of
    uniformly (prioritized replay over the policies): the loss writes each
    policy's per-policy KL as its priority (``OccupancyKLLoss``'s ``priority``
    key), the buffer is updated after every inner step, and the importance
    weights of the draw (``priority_weight`` in the mini-batch) correct the
    loss. The iterations stay those of the uniform rule.

    With ``checkpoint_path``, the trainer writes the loss module, the
    optimizer, the sampling generator and the iteration every
    ``checkpoint_interval`` iterations, every ``checkpoint_seconds`` of
    training (60 by default) and at the end (the trainer's
    ``save_trainer_file``, atomically: a temporary file moved into place), and
    :meth:`train` starts from that file when it exists, so an interrupted run
    resumes and ends with the same weights as an uninterrupted one.

    The checkpoint is one ``torch.save`` file of tensors and plain values
    (:meth:`state_dict`), read with ``torch.load(weights_only=True)``, not a
    ``torchrl.checkpoint.Checkpoint``: loading the latter's default directory
    format unpickles a pickled non-tensor field a crafted checkpoint holds
    (TorchRL 0.15, tensordict 0.15: ``tensordict.load`` runs with
    ``allow_pickle=None``, which unpickles; measured), the Trainer's
    ``Checkpoint`` integration restores the process-global RNG, and the
    checkpoints of runs in progress, and the scripts that read them, use this
    file.

    Args:
        loss_module: a TorchRL loss whose input is a ``[P]`` mini-batch of
            :func:`policy_dataset` (``OccupancyKLLoss`` or ``ActionKLLoss``).
        dataset: ``[D]`` TensorDict, one item per policy.

    Keyword Args:
        optimizer: defaults to ``Adam(loss_module.parameters(), lr)``.
        lr: learning rate of the default optimizer (the paper does not give it).
        batch_size: ``P``, policies per mini-batch (paper: 5).
        inner_steps: ``I``, gradient steps per mini-batch.
        iterations: mini-batches to train on; ``None`` for :func:`coverage_iterations`.
        coverage: the coverage probability of the default ``iterations``.
        logger: a TorchRL logger, or ``None``.
        log_interval: iterations per logged point.
        checkpoint_path: checkpoint file, or ``None`` for none.
        checkpoint_interval: iterations between checkpoints.
        checkpoint_seconds: also checkpoint once this many seconds of training
            passed since the last checkpoint (``None``: by iterations only), so
            a stop loses at most about that much work.
        seed: seed of the mini-batch draws.
        progress: show a tqdm progress bar (on a terminal; else a plain progress
            line every 30 s).
        eval_batch: a held-out ``[P']`` mini-batch of the dataset's layout, or ``None``.
        yardstick: a callable mapping the autoencoder to a ``TensorDict`` of
            scalars (:class:`~torchrl_opc.evaluation.CompressionYardstick`), or ``None``.
        yardstick_interval: iterations between two yardstick evaluations (and
            one at the end); required with ``yardstick``.
        device: where the autoencoder trains (``None``: where the loss module is).
            The loss module is moved there, and each mini-batch with it; the
            dataset stays where it is. Tested on the CPU only.
        clip_norm: clip each inner step's gradient norm to this (TorchRL's
            ``Trainer`` option), or ``None`` (the paper's Alg. 1: no clipping).
        sampler: how mini-batches are drawn: ``None`` for
            :class:`DistinctRandomSampler` (uniform, Alg. 1), or a
            :class:`~torchrl_opc.data.DistinctPrioritizedSampler` of
            ``len(dataset)`` items (its priorities are saved in checkpoints).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.modules import PolicyAutoencoder, PolicySpec
        >>> from torchrl_opc.objectives import OccupancyKLLoss
        >>> from torchrl_opc.trainers import CompressionTrainer
        >>> _ = torch.manual_seed(0)
        >>> spec = PolicySpec(obs_low=(-1.0, -1.0), obs_high=(1.0, 1.0), action_dim=1, hidden=(4,))
        >>> D, n, T = 12, 2, 10
        >>> data = TensorDict(
        ...     params=torch.randn(D, spec.num_params),
        ...     observation=torch.rand(D, n, T, 2) * 2 - 1,
        ...     action=torch.rand(D, n, T, 1) * 2 - 1,
        ...     collector=TensorDict(mask=torch.ones(D, n, T, dtype=torch.bool)),
        ...     batch_size=[D],
        ... )
        >>> ae = PolicyAutoencoder.from_dataset(data["params"], latent_dim=2)
        >>> trainer = CompressionTrainer(
        ...     OccupancyKLLoss(ae, spec, k=5), data, batch_size=3, inner_steps=2, progress=False
        ... )
        >>> trainer.iterations  # every policy drawn with probability >= 0.99
        17
        >>> history = trainer.train()
        >>> history["loss_occupancy_kl"].shape
        torch.Size([17])
    """

    def __init__(
        self,
        loss_module: LossModule,
        dataset: TensorDictBase,
        *,
        optimizer: torch.optim.Optimizer | None = None,
        lr: float = 1e-3,
        batch_size: int = 5,
        inner_steps: int = 10,
        iterations: int | None = None,
        coverage: float = 0.99,
        logger: Logger | None = None,
        log_interval: int = 10,
        checkpoint_path: str | os.PathLike | None = None,
        checkpoint_interval: int = 100,
        checkpoint_seconds: float | None = 60.0,
        seed: int = 0,
        progress: bool = True,
        eval_batch: TensorDictBase | None = None,
        yardstick: Callable[[nn.Module], TensorDictBase] | None = None,
        yardstick_interval: int | None = None,
        device: torch.device | str | None = None,
        clip_norm: float | None = None,
        sampler: DistinctRandomSampler | DistinctPrioritizedSampler | None = None,
    ) -> None:
        if not isinstance(loss_module, LossModule):
            raise TypeError(
                f"loss_module must be a torchrl LossModule, got {type(loss_module).__name__}."
            )
        if not isinstance(dataset, TensorDictBase) or dataset.batch_dims != 1:
            raise TypeError(
                "dataset must be a TensorDict with one batch dimension (one item per policy), "
                f"got {type(dataset).__name__} {list(getattr(dataset, 'batch_size', []))}."
            )
        self.loss_module = loss_module
        self.batch_size = check_positive_int("batch_size", batch_size)
        if batch_size > len(dataset):
            raise ValueError(
                f"batch_size must not exceed the dataset's {len(dataset)} policies, "
                f"got {batch_size}."
            )
        self.inner_steps = check_positive_int("inner_steps", inner_steps)
        # 1 - coverage must be a float strictly between 0 and 1, else the rule is 0 or log(0)
        if (
            isinstance(coverage, bool)
            or not isinstance(coverage, float)
            or not 0 < coverage < 1
            or not 0.0 < 1.0 - coverage < 1.0
        ):
            raise ValueError(
                "coverage must be a float probability in (0, 1) with 1 - coverage "
                f"representable in (0, 1) (about 1.2e-16 to 1 - 1.2e-16), got {coverage!r}."
            )
        self.iterations = (
            coverage_iterations(len(dataset), batch_size, coverage)
            if iterations is None
            else check_positive_int("iterations", iterations)
        )
        if self.iterations < 1:  # pragma: no cover - excluded by the coverage check
            raise ValueError(f"coverage={coverage!r} gives {self.iterations} iterations.")
        self.device = None if device is None else torch.device(device)
        if self.device is not None:
            loss_module.to(self.device)  # in place: a given optimizer keeps its parameters
        optimizer = optimizer or torch.optim.Adam(loss_module.parameters(), lr=lr)
        self.log_interval = check_positive_int("log_interval", log_interval)
        self.checkpoint_path = None if checkpoint_path is None else Path(checkpoint_path)
        self.checkpoint_interval = check_positive_int("checkpoint_interval", checkpoint_interval)
        self.checkpoint_seconds = (
            None
            if checkpoint_seconds is None
            else check_finite_float("checkpoint_seconds", checkpoint_seconds, non_negative=True)
        )
        self._saved_at = time.monotonic()  # of the last checkpoint (or of the start of train)
        self.generator = torch.Generator().manual_seed(seed)
        self.sampler = self._check_sampler(sampler, loss_module, len(dataset))
        replay_buffer = TensorDictReplayBuffer(
            storage=TensorStorage(dataset),
            sampler=self.sampler,
            batch_size=batch_size,
            generator=self.generator,
        )
        self.eval_batch = None if eval_batch is None else self._on_device(eval_batch.clone())
        if yardstick is not None and not callable(yardstick):
            raise TypeError(f"yardstick must be callable, got {type(yardstick).__name__}.")
        if yardstick is not None:
            check_positive_int("yardstick_interval", yardstick_interval)
        self.yardstick = yardstick
        self.yardstick_interval = yardstick_interval
        self.iteration = 0
        self.history: list[TensorDict] = []
        self.yardstick_history: list[dict] = []
        """``{"iteration": i, **scalars}`` of every yardstick evaluation."""
        self._stepper = _InnerStepper()
        self._window: list[TensorDict] = []  # the iterations since the last logged point
        super().__init__(
            collector=_MiniBatchCollector(replay_buffer, self.generator),
            total_frames=self.iterations,  # one frame per mini-batch
            frame_skip=1,
            optim_steps_per_batch=self.inner_steps,
            loss_module=loss_module,
            optimizer=optimizer,
            optimization_stepper=self._stepper,
            replay_buffer=replay_buffer,
            batch_size=batch_size,
            logger=logger,
            progress_bar=progress and interactive(),  # a log file gets plain lines instead
            save_trainer_file=self.checkpoint_path,
            save_trainer_interval=self.checkpoint_interval - 1,  # saves once it has elapsed
            log_interval=0,  # the hooks below decide when
            auto_log_optim_steps=False,
            clip_norm=None
            if clip_norm is None
            else check_finite_float("clip_norm", clip_norm, positive=True),
        )
        trainer_progress(self, "compression", unit="iterations", enabled=progress)
        if self.device is not None:
            self.register_op("batch_process", self._on_device)
        self._prepare = getattr(loss_module, "prepare", None)
        if self._prepare is not None:
            self.register_op("batch_process", self._prepare_mini_batch)
        self.register_op("process_optim_batch", _mini_batch)
        self.register_op("post_steps", self._end_iteration)
        self.register_op("post_steps_log", self._log_window)
        if self.eval_batch is not None:
            self.register_op("post_steps_log", self._log_eval)
        if yardstick is not None:
            self.register_op("post_steps_log", self._log_yardstick)
        self._fingerprint = self._make_fingerprint(dataset, seed)
        self._checkpoint_iteration: int | None = None  # of the last checkpoint written or read

    @staticmethod
    def _check_sampler(
        sampler: object, loss_module: LossModule, num_policies: int
    ) -> DistinctRandomSampler | DistinctPrioritizedSampler:
        """The mini-batch sampler: uniform by default, or a prioritized one fit for the loss."""
        if sampler is None:
            return DistinctRandomSampler()
        if type(sampler) is DistinctRandomSampler:
            return sampler
        if not isinstance(sampler, DistinctPrioritizedSampler):
            raise TypeError(
                "sampler must be None, a DistinctRandomSampler or a DistinctPrioritizedSampler "
                f"(a checkpoint can hold their state), got {type(sampler).__name__}."
            )
        if sampler.max_capacity != num_policies:
            raise ValueError(
                f"sampler must hold the dataset's {num_policies} policies, got a "
                f"DistinctPrioritizedSampler of max_capacity={sampler.max_capacity}."
            )
        if not hasattr(getattr(loss_module, "tensor_keys", None), "priority"):
            raise ValueError(
                "sampler=DistinctPrioritizedSampler needs a loss that writes each policy's "
                f"priority (OccupancyKLLoss), got {type(loss_module).__name__}."
            )
        return sampler

    def _make_fingerprint(self, dataset: TensorDictBase, seed: int) -> dict:
        """What determines this run's weights, recorded in (and checked against) checkpoints.

        The loss class and its hyperparameters (``k``, ``action_std``,
        ``bandwidth``, ``particle_stride``, ``self_normalized``,
        ``length_normalized`` where present), the mini-batch
        schedule, the optimizer and its learning rates, the seed, the dataset
        (size, per-item shapes and the SHA-256 of its parameters) and the
        autoencoder's ``latent_dim`` and ``state_dict`` shapes. Plain values only.
        """
        loss = self.loss_module
        params_key = getattr(getattr(loss, "tensor_keys", None), "params", "params")
        params = dataset.get(params_key, None)
        autoencoder = getattr(loss, "autoencoder", None)
        return {
            "loss": type(loss).__name__,
            "loss_hyperparameters": {
                name: getattr(loss, name)
                for name in _LOSS_HYPERPARAMETERS
                if isinstance(getattr(loss, name, None), int | float | str)
                and (
                    name not in _UNRECORDED_DEFAULTS
                    or getattr(loss, name) != _UNRECORDED_DEFAULTS[name]
                )
            },
            "batch_size": self.batch_size,
            "inner_steps": self.inner_steps,
            "iterations": self.iterations,
            "optimizer": type(self.optimizer).__name__,
            "lr": [float(group["lr"]) for group in self.optimizer.param_groups],
            "seed": int(seed),
            "dataset_size": len(dataset),
            "dataset_shapes": {
                "/".join(key) if isinstance(key, tuple) else key: list(value.shape[1:])
                for key, value in dataset.items(include_nested=True, leaves_only=True)
                if isinstance(value, torch.Tensor)
            },
            "dataset_params_sha256": (
                tensor_digest(params.to(torch.float32))
                if isinstance(params, torch.Tensor)
                else None
            ),
            TRAJECTORIES_FIELD: _trajectories_digest(dataset, params_key),
            "latent_dim": getattr(autoencoder, "latent_dim", None),
            "state_shapes": {key: list(value.shape) for key, value in loss.state_dict().items()},
            # recorded when set only: the fingerprints of runs without clipping stay as they were
            **({} if self.clip_norm is None else {"clip_norm": self.clip_norm}),
            **(
                {"sampler": {"alpha": sampler.alpha, "beta": sampler.beta, "eps": sampler.eps}}
                if isinstance(sampler := self.sampler, DistinctPrioritizedSampler)
                else {}
            ),
        }

    def fingerprint(self) -> dict:
        """The run's fingerprint (see ``_make_fingerprint``), stored in every checkpoint."""
        return copy.deepcopy(self._fingerprint)

    def _on_device(self, batch: TensorDictBase) -> TensorDictBase:
        """A batch on the trainer's ``device`` (the ``batch_process`` hook when one is set)."""
        return batch if self.device is None else batch.to(self.device)

    def _prepare_mini_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch_process``: the loss's ``prepare`` on the collected mini-batch."""
        return batch.set(POLICIES_KEY, self._prepare(batch.get(POLICIES_KEY)))

    def _end_iteration(self) -> None:
        """``post_steps``: the iteration is done; its mean loss outputs join the history."""
        out = self._stepper.iteration_mean()
        self.iteration += 1
        self.history.append(out)
        self._window.append(out)
        due = self.checkpoint_seconds is not None and (
            time.monotonic() - self._saved_at >= self.checkpoint_seconds
        )
        if self.checkpoint_path is not None and due and self.iteration < self.iterations:
            self._save_trainer()  # by time, between the interval's checkpoints

    def _log_point(self) -> bool:
        return self.iteration % self.log_interval == 0 or self.iteration == self.iterations

    def _log_window(self, batch: TensorDictBase) -> dict | None:
        """``post_steps_log``: the window's mean loss outputs at logged points (and on the bar)."""
        if not self._log_point():
            return None
        mean = torch.stack(self._window).mean(0)
        self._window.clear()
        return {**_flatten(mean), "log_pbar": True}

    def _log_eval(self, batch: TensorDictBase) -> dict | None:
        """``post_steps_log``: the loss outputs on the held-out batch at logged points."""
        if not self._log_point():
            return None
        return _flatten(self.evaluate(self.eval_batch), "eval")

    def _log_yardstick(self, batch: TensorDictBase) -> dict | None:
        """``post_steps_log``: the yardstick every ``yardstick_interval`` iterations, at the end."""
        if self.iteration % self.yardstick_interval and self.iteration != self.iterations:
            return None
        scalars = _flatten(self.yardstick(self.loss_module.autoencoder), "yardstick")
        self.yardstick_history.append({"iteration": self.iteration, **scalars})
        return scalars

    def _diverged(self, inner: int, problem: str) -> None:
        """Raise the ``RuntimeError`` of a non-finite loss or parameter in an inner step."""
        if self.checkpoint_path is None:
            kept = "no checkpoint_path was given, so there is no checkpoint to resume from"
        elif self._checkpoint_iteration is None:
            kept = f"no checkpoint was written yet ({str(self.checkpoint_path)!r} is untouched)"
        else:
            kept = (
                f"the last checkpoint, {str(self.checkpoint_path)!r} of iteration "
                f"{self._checkpoint_iteration}, is kept as it was"
            )
        raise RuntimeError(
            f"training stopped at iteration {self.iteration + 1} of {self.iterations} (inner "
            f"step {inner + 1} of {self.inner_steps}): {problem}; {kept}. Check the dataset "
            "for extreme values, or lower the learning rate, then train again."
        )

    def train(self) -> TensorDict:
        """Run (or resume) training until ``iterations`` mini-batches are done.

        A checkpoint at :attr:`checkpoint_path` is read first (tensors and plain
        values only) and refused, before anything is loaded, unless its
        fingerprint is this run's (see :meth:`load_state_dict`). If a step
        fails (e.g. a non-finite loss), nothing more is saved: the last
        checkpoint stays as it was.

        Returns:
            ``[iterations]`` TensorDict of the per-iteration loss outputs
            (each the mean over the iteration's inner steps).

        Raises:
            ValueError: naming the checkpoint file, if it is of another run.
            RuntimeError: if the loss or the parameters become non-finite.
        """
        if self.checkpoint_path is not None and self.checkpoint_path.exists():
            self.load_from_file(self.checkpoint_path)
        self._saved_at = time.monotonic()  # the time-based checkpoints count from here
        if self.iteration < self.iterations:
            super().train()
        return torch.stack(self.history)

    @staticmethod
    def read_checkpoint(file: str | os.PathLike) -> dict:
        """The state a checkpoint of :meth:`save` holds, its size and SHA-256 checked.

        Raises:
            ValueError: naming the file, if it is not such a checkpoint or is damaged.
        """
        return load_checked(Path(file), CHECKPOINT_FORMAT, CHECKPOINT_VERSION, _WHAT, _REMEDY)

    def load_from_file(self, file: str | os.PathLike) -> CompressionTrainer:
        """Resume from a checkpoint :meth:`save` wrote (tensors and plain values only).

        Raises:
            ValueError: naming the file, if it is of another run or holds
                non-finite values (nothing is loaded).
        """
        path = Path(file)
        state = self.read_checkpoint(path)
        try:
            self.load_state_dict(state)
        except ValueError as error:
            raise ValueError(f"{str(path)!r}: {error}") from None
        self._checkpoint_iteration = self.iteration
        return self

    def _save_trainer(self) -> None:
        """The trainer's scheduled checkpoint: :meth:`save` to :attr:`checkpoint_path`."""
        self.save(self.checkpoint_path)
        self._checkpoint_iteration = self.iteration
        self._saved_at = time.monotonic()

    def evaluate(self, batch: TensorDictBase) -> TensorDict:
        """The loss outputs on ``batch`` without gradient (e.g. a held-out mini-batch)."""
        with torch.no_grad():
            return self.loss_module(batch).detach().float()

    def state_dict(self) -> dict:
        """Everything :meth:`train` needs to resume exactly."""
        return {
            "loss_module": self.loss_module.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "iteration": self.iteration,
            "iterations": self.iterations,
            "history": torch.stack(self.history).to_dict() if self.history else None,
            "yardstick_history": self.yardstick_history,
            "fingerprint": self.fingerprint(),
            "sampler": self.sampler.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict`; refuses one of another run before loading anything.

        The state's fingerprint (loss and hyperparameters, batch size, inner
        steps, iterations, optimizer and learning rates, seed, dataset size,
        shapes and parameter digest, ``latent_dim`` and weight shapes) must equal
        this trainer's; a state without one (written by an older torchrl_opc) is
        accepted only with this trainer's ``iterations`` and weight shapes.
        NaN or infinite values are refused too.

        Raises:
            ValueError: listing each differing field (the checkpoint's value and
                this trainer's), or naming the non-finite entry.
        """
        if not isinstance(state, dict) or not {"loss_module", "optimizer", "generator"} <= set(
            state
        ):
            raise ValueError(
                "the checkpoint is not a CompressionTrainer state (expected a dict with "
                f"loss_module, optimizer, generator, iteration), got {type(state).__name__} "
                f"with {sorted(state) if isinstance(state, dict) else 'no keys'}."
            )
        found = state.get("fingerprint")
        expected = self.fingerprint()
        if found is None:  # an older checkpoint: check what it holds
            shapes = {
                key: list(value.shape)
                for key, value in state["loss_module"].items()
                if isinstance(value, torch.Tensor)
            }
            found = {"iterations": state.get("iterations"), "state_shapes": shapes}
            expected = {key: expected[key] for key in found}
            if found == expected:
                warnings.warn(
                    "the compression checkpoint has no fingerprint (an older torchrl_opc "
                    "wrote it): only its iterations and weight shapes could be checked.",
                    stacklevel=2,
                )
        elif isinstance(found, dict) and TRAJECTORIES_FIELD not in found:
            expected = {key: value for key, value in expected.items() if key != TRAJECTORIES_FIELD}
            if found == expected:
                warnings.warn(
                    "the compression checkpoint does not record which trajectories it was "
                    "trained on (an older torchrl_opc wrote it): the rest of its fingerprint "
                    "matches.",
                    stacklevel=2,
                )
        if found != expected:
            diff = describe_differences(
                differences(found, expected),
                "{field}={found!r} in the checkpoint, {field}={expected!r} here",
            )
            raise ValueError(
                f"the checkpoint is of another run: {diff}. Nothing was loaded: use another "
                "checkpoint_path, or delete the file to train this run from the start."
            )
        where = find_non_finite({k: state[k] for k in ("loss_module", "optimizer")})
        if where is not None:
            raise ValueError(
                f"the checkpoint holds NaN or infinite values at {where}; nothing was loaded: "
                "delete it to train from the start."
            )
        iteration, history = state.get("iteration"), state.get("history")
        logged = 0 if history is None else len(next(iter(history.values()), ()))
        if not is_count(iteration) or iteration > self.iterations or logged != iteration:
            raise ValueError(
                f"the checkpoint's iteration {iteration!r} does not match its own history "
                f"({logged} iterations logged, at most {self.iterations}): it is damaged; "
                "nothing was loaded: delete it to train from the start."
            )
        self.sampler.load_state_dict(state.get("sampler", {}))  # checks before it writes
        self.loss_module.load_state_dict(state["loss_module"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.iteration = state["iteration"]
        # TorchRL's counters: one frame per iteration, checkpoints at the iterations saved
        self.collected_frames = self._last_save = self.iteration
        self._optim_count = self.iteration * self.inner_steps
        history = state["history"]
        self.history = (
            []
            if history is None
            else list(TensorDict(history, batch_size=[len(next(iter(history.values())))]).unbind(0))
        )
        self.yardstick_history = list(state.get("yardstick_history", []))

    def save(self, path: str | os.PathLike) -> None:
        """Write :meth:`state_dict` to ``path`` atomically, with its size and SHA-256."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_checked(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, self.state_dict())
