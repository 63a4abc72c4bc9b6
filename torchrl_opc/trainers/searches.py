"""Many PGPE searches driven by TorchRL's :class:`~torchrl.trainers.Trainer`.

* :class:`PGPESearchLoss`: a ``LossModule`` whose ``loss_pgpe`` is the sum of
  the PGPE surrogates of the generations in a batch (each search's own);
* :class:`PGPESearchStepper`: the optimization step: one PGPE update of each
  search whose generation is in the batch;
* :class:`PGPESearchTrainer`: the ``Trainer`` over a
  :class:`~torchrl_opc.collectors.SearchCollector`, checkpointed to one file
  that resumes exactly.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule
from torchrl.record.loggers import Logger
from torchrl.trainers import OptimizationStepper, Trainer
from tqdm.auto import tqdm

from torchrl_opc._progress import ProgressLines, progress_bar
from torchrl_opc.collectors.searches import Search, SearchCollector
from torchrl_opc.objectives._keys import LossKeysMixin
from torchrl_opc.optim.pgpe import PGPE
from torchrl_opc.trainers._checkpoint import CheckpointedTrainer

__all__ = ["PGPESearchLoss", "PGPESearchStepper", "PGPESearchTrainer"]


class PGPESearchLoss(LossKeysMixin, LossModule):
    """The PGPE updates of many searches as one TorchRL loss.

    Reads a batch of ``K`` ended generations (what
    :class:`~torchrl_opc.collectors.SearchCollector` yields): generation ``k``
    belongs to search ``batch["search"][k]`` and its solutions scored
    ``batch["fitness"][k]``. ``loss_pgpe`` sums each search's
    :meth:`~torchrl_opc.optim.PGPE.surrogate_loss`; the searches share no
    parameter, so its gradient in each search's ``(center, stdev)`` is that
    search's own ascent step. :meth:`surrogates` gives them one by one, for
    :class:`PGPESearchStepper` (one ``PGPE.update`` each).

    Args:
        searches: the optimizers, in the collector's order.

    Input keys (configurable with :meth:`set_keys`; batch size ``[K]``):
        * ``search``: each generation's search index ``[K]``.
        * ``fitness``: each generation's fitnesses ``[K, popsize]`` (a lazy stack
          when the searches differ in popsize: row ``k`` is ``[popsize_k]``).

    Output entries: ``loss_pgpe`` and the detached ``fitness_mean`` (over the
    batch's solutions) and ``generations`` (``K``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.optim import PGPE
        >>> from torchrl_opc.trainers import PGPESearchLoss
        >>> searches = [PGPE(2, 4, seed=s) for s in range(3)]
        >>> _ = [s.ask() for s in searches]
        >>> batch = TensorDict(search=torch.tensor([2, 0]), fitness=torch.randn(2, 4))
        >>> out = PGPESearchLoss(searches)(batch.auto_batch_size_(1))
        >>> out["loss_pgpe"].backward()
        >>> searches[1].center.grad is None, searches[2].center.grad.shape
        (True, torch.Size([2]))
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            search: each generation's search index.
            fitness: each generation's fitnesses.
        """

        search: NestedKey = "search"
        fitness: NestedKey = "fitness"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    DEFAULT_OUT_KEYS = ("loss_pgpe", "fitness_mean", "generations")

    def __init__(self, searches: Sequence[PGPE]) -> None:
        super().__init__()
        if not len(searches) or not all(isinstance(s, PGPE) for s in searches):
            raise TypeError("searches must be a non-empty sequence of PGPE.")
        self.searches = nn.ModuleList(searches)

    def _input_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.search, self.tensor_keys.fitness]

    def surrogates(self, tensordict: TensorDictBase) -> list[tuple[PGPE, torch.Tensor]]:
        """``(search, surrogate loss)`` of every generation in the batch, in its order."""
        indices = tensordict.get(self.tensor_keys.search).tolist()
        known = all(0 <= i < len(self.searches) for i in indices)
        if len(set(indices)) != len(indices) or not known:
            raise ValueError(
                f"the batch's {self.tensor_keys.search!r} must hold distinct indices in "
                f"[0, {len(self.searches)}), got {indices}."
            )
        fitness = self._fitness(tensordict)
        return [
            (self.searches[i], self.searches[i].surrogate_loss(fitness[k]))
            for k, i in enumerate(indices)
        ]

    def _fitness(self, tensordict: TensorDictBase) -> list[torch.Tensor]:
        """Each generation's ``[popsize]`` fitnesses (rows of a lazy stack may differ)."""
        return [row.get(self.tensor_keys.fitness) for row in tensordict.unbind(0)]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The summed surrogate of a batch of generations.

        Args:
            tensordict: the ``[K]`` batch.

        Returns:
            A ``TensorDict(batch_size=[])`` with the output entries above.
        """
        return self.outputs(tensordict, [loss for _, loss in self.surrogates(tensordict)])

    def outputs(self, tensordict: TensorDictBase, losses: list[torch.Tensor]) -> TensorDict:
        """The output entries of the batch ``tensordict`` whose surrogates are ``losses``."""
        fitness = torch.cat([row.float().flatten() for row in self._fitness(tensordict)])
        return TensorDict(
            loss_pgpe=torch.stack(losses).sum(),
            fitness_mean=fitness.mean().detach(),
            generations=torch.tensor(len(losses)),
            batch_size=[],
        )


class PGPESearchStepper(OptimizationStepper):
    """The optimization step of :class:`PGPESearchTrainer`: one PGPE update per generation.

    Each generation's surrogate goes to its own search's
    :meth:`~torchrl_opc.optim.PGPE.update` (center's Adam, capped stdev,
    learning-rate decay). Stateless: the optimizers live in the loss module.
    """

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        """Update every search of ``sub_batch``; the detached loss entries."""
        losses = []
        for search, loss in trainer.loss_module.surrogates(sub_batch):
            search.update(loss)
            losses.append(loss.detach())
        return trainer.loss_module.outputs(sub_batch, losses)


class PGPESearchTrainer(CheckpointedTrainer):
    """Many PGPE searches in one batched env, driven by TorchRL's ``Trainer``.

    Each collected batch is the generations that ended since the last one
    (:class:`~torchrl_opc.collectors.SearchCollector`: one env kept full, every
    search's next generation queued when its own episodes end);
    :class:`PGPESearchLoss` and :class:`PGPESearchStepper` update each of
    their searches; the collector queues their next generations on the next
    batch. The run ends when every search's env-step budget is spent. TorchRL's
    frame count, :attr:`collected_frames`, is the valid env steps of all
    searches' training episodes (evaluation episodes are not counted); each
    search's learning curve is its ``Search.curve``.

    With ``save_trainer_file``, the whole set is checkpointed to that one file
    after every batch (atomically, with its size and SHA-256; see
    :class:`~torchrl_opc.trainers._checkpoint.CheckpointedTrainer`), and
    :meth:`load_from_file` resumes exactly: the generations running at the
    save are rerun from their pending populations (each episode is seeded by
    its search, generation and index), so a killed run ends with the same
    floats as one never stopped.

    Args:
        env_name: the env every search runs in.
        searches: the searches (tasks, decoders, dims and budgets may differ).

    Keyword Args:
        num_slots: env slots (default: every search's generation at once).
        evaluation_episodes: episodes per evaluation of a center (0: none).
        evaluation_interval: training env steps between evaluations.
        evaluation_seed: seed of the evaluation episodes.
        logger: a TorchRL logger, or ``None``.
        save_trainer_file: checkpoint file, or ``None``.
        progress_bar: show a tqdm bar of the env steps over all budgets (on a terminal;
            else a plain progress line every 30 s).
        num_threads: native threads of a MuJoCo env.

    Examples:
        >>> import torch
        >>> from torchrl_opc.collectors import Search
        >>> from torchrl_opc.modules import PolicyAutoencoder, PolicySpec
        >>> from torchrl_opc.optim import PGPE
        >>> from torchrl_opc.trainers import PGPESearchTrainer
        >>> decoder = PolicyAutoencoder(PolicySpec.for_env("hopper").num_params, 2).decode
        >>> searches = [
        ...     Search(PGPE(2, 4, seed=s), task, env_steps=100, decoder=decoder, seed=s)
        ...     for s, task in enumerate(["forward", "backward", "standstill"])
        ... ]
        >>> trainer = PGPESearchTrainer("hopper", searches, progress_bar=False)
        >>> trainer.train()
        >>> all(s.done for s in searches), trainer.collected_frames >= 300
        (True, True)
    """

    CHECKPOINT_FORMAT = "torchrl_opc.PGPESearchTrainer"
    CHECKPOINT_VERSION = 1

    def __init__(
        self,
        env_name: str,
        searches: Sequence[Search],
        *,
        num_slots: int | None = None,
        evaluation_episodes: int = 0,
        evaluation_interval: int = 1,
        evaluation_seed: int = 0,
        logger: Logger | None = None,
        save_trainer_file: str | os.PathLike | None = None,
        progress_bar: bool = True,
        num_threads: int | None = None,
    ) -> None:
        checked = None
        if save_trainer_file is not None:
            save_trainer_file = Path(save_trainer_file)
            checked = self.check_checkpoint_target(save_trainer_file)
        collector = SearchCollector(
            env_name,
            searches,
            num_slots=num_slots,
            evaluation_episodes=evaluation_episodes,
            evaluation_interval=evaluation_interval,
            evaluation_seed=evaluation_seed,
            num_threads=num_threads,
        )
        super().__init__(
            collector=collector,
            total_frames=math.inf,  # no bound: the searches' budgets end the run
            frame_skip=1,
            optim_steps_per_batch=1,
            loss_module=PGPESearchLoss([search.pgpe for search in collector.searches]),
            optimization_stepper=PGPESearchStepper(),
            logger=logger,
            progress_bar=False,  # TorchRL's bar has no total here: the env steps' bar below
            save_trainer_file=save_trainer_file,
            save_trainer_interval=1,  # every batch
            log_interval=0,  # every batch
        )
        self.searches = collector.searches
        self.register_op("pre_steps_log", self._log_env_steps)
        self._bar: tqdm | ProgressLines | None = None
        if progress_bar:
            self.register_op("setup", self._open_bar)
            self.register_op("post_steps_log", self._advance_bar)
            self.register_op("shutdown", self._close_bar)
        self._written = checked

    def _log_env_steps(self, batch: TensorDictBase) -> dict:
        return {"env_steps": self.collected_frames}

    def _open_bar(self) -> None:
        total = sum(search.env_steps for search in self.searches)
        self._bar = progress_bar("searches", total, unit="env steps", initial=self._budget_used())

    def _budget_used(self) -> int:
        return sum(min(s.env_steps_used, s.env_steps) for s in self.searches)

    def _advance_bar(self, batch: TensorDictBase) -> None:
        self._bar.update(self._budget_used() - self._bar.n)
        self._bar.set_postfix(done=sum(s.done for s in self.searches))

    def _close_bar(self) -> None:
        self._bar.close()
