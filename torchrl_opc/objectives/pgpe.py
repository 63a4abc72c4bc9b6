"""The PGPE update as a TorchRL loss (Sec. 3 eq. 4, Sec. 4 item 3).

* :func:`episode_returns`: the return of each env slot's episode in a
  generation batch;
* :class:`PGPELoss`: a ``LossModule`` whose surrogate loss has the PGPE update
  as its gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_opc._checks import check_positive_int
from torchrl_opc.data.trajectory_store import MASK_KEY
from torchrl_opc.objectives._keys import LossKeysMixin
from torchrl_opc.optim.pgpe import PGPE

__all__ = ["PGPELoss", "episode_returns"]


def episode_returns(
    batch: TensorDictBase,
    reward_key: NestedKey = ("next", "reward"),
    mask_key: NestedKey = MASK_KEY,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Return and length of each env slot's episode in a ``[slots, T]`` generation batch.

    Args:
        batch: one episode per slot, as :class:`~torchrl_opc.collectors.GenerationCollector`
            and :func:`~torchrl_opc.collectors.rollout_population` return it.
        reward_key: per-step rewards ``[slots, T, 1]``.
        mask_key: valid steps ``[slots, T]`` (TorchRL's ``("collector", "mask")``).

    Returns:
        ``(returns [slots], lengths [slots])``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.objectives import episode_returns
        >>> mask = torch.tensor([[1, 1, 0, 0], [1, 1, 1, 1]], dtype=torch.bool)
        >>> batch = TensorDict(
        ...     {("next", "reward"): torch.ones(2, 4, 1), ("collector", "mask"): mask}, [2, 4]
        ... )
        >>> episode_returns(batch)
        (tensor([2., 4.]), tensor([2, 4]))
    """
    if batch.batch_dims != 2:
        raise ValueError(f"batch must have batch size [slots, T], got {list(batch.batch_size)}.")
    mask = batch.get(mask_key)
    reward = batch.get(reward_key).reshape(*batch.batch_size)
    return (reward * mask).sum(1), mask.sum(1)


class PGPELoss(LossKeysMixin, LossModule):
    """The PGPE update as a TorchRL loss: ``loss_pgpe``'s gradient is minus eq. 4's ascent step.

    Reads a batch of ``popsize * episodes_per_solution`` env slots (slot ``j``
    evaluates solution ``j // episodes_per_solution`` of the last ``pgpe.ask()``),
    takes each solution's fitness as the mean return of its slots' episodes,
    and returns :meth:`PGPE.surrogate_loss` of it. :meth:`PGPE.update` (one
    optimization step of both the center and the stdev) applies it.

    Args:
        pgpe: the optimizer whose ``center`` and ``stdev`` this loss trains.

    Keyword Args:
        episodes_per_solution: env slots per solution.

    Input keys (``in_keys``, configurable with :meth:`set_keys`; batch ``[slots, T]``):
        * ``reward``: per-step rewards ``[slots, T, 1]`` (``("next", "reward")``).
        * ``mask``: valid steps of each slot's episode ``[slots, T]``
          (TorchRL's ``("collector", "mask")``).

    Output entries (``out_keys``): ``loss_pgpe``, and the detached diagnostics
    ``fitness_mean``, ``fitness_max``, ``stdev_mean`` and ``episode_steps``
    (env steps of the evaluated episodes).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.objectives import PGPELoss
        >>> from torchrl_opc.optim import PGPE
        >>> pgpe = PGPE(2, 4, seed=0)
        >>> _ = pgpe.ask()
        >>> reward, mask = torch.randn(4, 5, 1), torch.ones(4, 5, dtype=torch.bool)
        >>> batch = TensorDict({("next", "reward"): reward, ("collector", "mask"): mask}, [4, 5])
        >>> loss_fn = PGPELoss(pgpe)
        >>> loss_fn.in_keys
        [('next', 'reward'), ('collector', 'mask')]
        >>> out = loss_fn(batch)
        >>> out["loss_pgpe"].backward()
        >>> pgpe.center.grad.shape, int(out["episode_steps"])
        (torch.Size([2]), 20)
        >>> _ = loss_fn.select_out_keys("loss_pgpe")
        >>> torch.equal(loss_fn(next_reward=reward, collector_mask=mask), out["loss_pgpe"])
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            reward: per-step rewards of the collected batch.
            mask: valid steps of each slot's episode.
        """

        reward: NestedKey = ("next", "reward")
        mask: NestedKey = MASK_KEY

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    DEFAULT_OUT_KEYS = ("loss_pgpe", "fitness_mean", "fitness_max", "stdev_mean", "episode_steps")

    def __init__(self, pgpe: PGPE, *, episodes_per_solution: int = 1) -> None:
        super().__init__()
        if not isinstance(pgpe, PGPE):
            raise TypeError(f"pgpe must be a PGPE, got {type(pgpe).__name__}.")
        self.pgpe = pgpe
        self.episodes_per_solution = check_positive_int(
            "episodes_per_solution", episodes_per_solution
        )

    def _input_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.reward, self.tensor_keys.mask]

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

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The surrogate loss of one generation's batch.

        Args:
            tensordict: the ``[slots, T]`` batch of one generation.

        Returns:
            A ``TensorDict(batch_size=[])`` with the output entries above.

        Raises:
            ValueError: if the batch is not ``[popsize * episodes_per_solution, T]``.
        """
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
