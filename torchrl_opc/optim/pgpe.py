"""PGPE: policy gradients with parameter-based exploration (Sec. 3 eq. 4, App. E).

* :func:`fitness_shaping`: centered ranks or z-scores of a population's fitnesses;
* :func:`pgpe_gradients`: the symmetric-sampling estimate of eq. 4's gradient;
* :class:`PGPE`: the ask/tell optimizer the paper runs in the latent space.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from torchrl_opc._checks import (
    check_finite_float,
    check_memory_request,
    check_positive_int,
    check_seed,
    find_non_finite,
)

__all__ = ["PGPE", "PGPESet", "fitness_shaping", "pgpe_gradients"]

FitnessShaping = Literal["centered_ranking", "normalize", "none"]
FITNESS_SHAPINGS = ("centered_ranking", "normalize", "none")


def fitness_shaping(fitness: torch.Tensor, method: FitnessShaping) -> torch.Tensor:
    """Rescale the fitnesses of one population before the gradient estimate.

    Args:
        fitness: ``[popsize]`` raw fitnesses (higher is better).
        method: ``"centered_ranking"`` (ranks mapped linearly onto ``[-0.5, 0.5]``,
            ties broken by order, as in pgpelib and EvoTorch), ``"normalize"``
            (zero mean, unit standard deviation; all zeros when the fitnesses are
            equal; computed in float64 after dividing by the largest magnitude,
            so huge finite fitnesses do not overflow) or ``"none"``.

    Returns:
        ``[popsize]`` shaped fitnesses.

    Examples:
        >>> import torch
        >>> from torchrl_opc.optim import fitness_shaping
        >>> fitness_shaping(torch.tensor([3.0, -1.0, 10.0]), "centered_ranking").tolist()
        [0.0, -0.5, 0.5]
    """
    if method == "centered_ranking":
        ranks = torch.empty_like(fitness)
        ranks[fitness.argsort()] = torch.arange(len(fitness), dtype=fitness.dtype)
        return ranks / max(len(fitness) - 1, 1) - 0.5
    if method == "normalize":
        scaled = fitness.to(torch.float64)
        magnitude = scaled.abs().max() if len(scaled) else scaled.new_zeros(())
        if magnitude > 0:
            scaled = scaled / magnitude  # z-scores are scale-free: this only avoids overflow
        std = scaled.std()
        centered = scaled - scaled.mean()
        shaped = centered / std if std > 0 else torch.zeros_like(scaled)
        return shaped.to(fitness.dtype)
    if method == "none":
        return fitness
    raise ValueError(f"fitness_shaping must be one of {FITNESS_SHAPINGS}, got {method!r}.")


def pgpe_gradients(
    noise: torch.Tensor,
    fitness_plus: torch.Tensor,
    fitness_minus: torch.Tensor,
    stdev: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ascent directions of eq. 4 for ``(mu, sigma)`` from symmetric samples.

    Eq. 4 estimates ``grad_phi J = E[grad_phi log nu_phi(z) R(z)]`` for the
    hyper-policy ``nu = N(mu, diag sigma^2)``. With symmetric (antithetic)
    samples ``z = mu +- eps`` (Sehnke et al. 2010, "Parameter-exploring policy
    gradients", eqs. 8-9; pgpelib; EvoTorch), the per-pair estimates are

    * center: ``eps * (f+ - f-) / 2``,
    * stdev: ``((f+ + f-) / 2 - b) * (eps^2 - sigma^2) / sigma``, with the
      baseline ``b`` the mean fitness of the population,

    averaged over the pairs (the ``sigma^2`` and ``sigma^3`` factors of the
    exact log-density gradient are absorbed in the step sizes, as in the
    references). The stdev estimate uses the pair's *mean* fitness: an estimate
    built from ``f+ - f-`` times ``(eps^2 - 1)`` has zero expectation, which
    turns ``sigma`` into a random walk.

    Args:
        noise: ``[pairs, dim]`` perturbations ``eps ~ N(0, sigma^2)``.
        fitness_plus: ``[pairs]`` (shaped) fitnesses of ``mu + eps``.
        fitness_minus: ``[pairs]`` (shaped) fitnesses of ``mu - eps``.
        stdev: ``[dim]`` current ``sigma``.

    Returns:
        ``(grad_center [dim], grad_stdev [dim])``, directions of increasing fitness.
    """
    baseline = (fitness_plus.mean() + fitness_minus.mean()) / 2
    grad_center = ((fitness_plus - fitness_minus) / 2) @ noise / len(noise)
    pair_mean = (fitness_plus + fitness_minus) / 2 - baseline
    grad_stdev = pair_mean @ ((noise**2 - stdev**2) / stdev) / len(noise)
    return grad_center, grad_stdev


class PGPE(nn.Module):
    """PGPE with a Gaussian hyper-policy, symmetric sampling and Adam on the center.

    The optimizer of the paper's latent behavior optimization (Sec. 3 eq. 4,
    App. E): :meth:`ask` draws ``popsize`` solutions ``mu +- eps``,
    ``eps ~ N(0, diag sigma^2)``; :meth:`tell` shapes their fitnesses, forms
    :func:`pgpe_gradients`, and steps the center with ``torch.optim.Adam``
    (``betas=(0.1, 0.999)``: the paper lowers the first-moment decay "to prevent
    overshooting high-reward regions") and the stdev with plain gradient ascent
    (``torch.optim.SGD``), each with its own learning rate and an
    :class:`~torch.optim.lr_scheduler.ExponentialLR` decay. A step may change
    each ``sigma_d`` by at most ``max_stdev_change * sigma_d``, and ``sigma``
    stays above ``min_stdev``.

    ``center`` and ``stdev`` are ``nn.Parameter`` s: :meth:`surrogate_loss`
    gives a scalar whose gradient is minus the ascent directions, so a TorchRL
    ``LossModule`` or any ``torch.optim`` loop can drive them too.

    Args:
        dim: dimension of the search space (``latent_dim``, or the number of
            policy parameters for P-PGPE).
        popsize: solutions per generation, even (paper: 8).

    Keyword Args:
        center_init: initial center, a finite float or ``[dim]`` tensor.
        stdev_init: initial ``sigma``, a finite float or ``[dim]`` tensor, ``> 0``.
        center_lr: Adam learning rate of the center, finite and ``> 0``.
        stdev_lr: learning rate of the stdev, finite and ``> 0``.
        betas: Adam betas of the center, each in ``[0, 1)``.
        lr_decay: ``gamma`` of the exponential decay of both learning rates,
            applied after every :meth:`tell`, in ``(0, 1]``.
        max_stdev_change: cap on the relative stdev change per step, finite and ``> 0``.
        min_stdev: floor of ``sigma``, finite and ``> 0``.
        fitness_shaping: see :func:`fitness_shaping`.
        seed: seed of the sampling generator, an int in ``[0, 2**63 - 1]``.

    Raises:
        ValueError: naming the argument, for any value outside these ranges
            (NaN and infinities included).

    Examples:
        >>> import torch
        >>> from torchrl_opc.optim import PGPE
        >>> pgpe = PGPE(2, 8, center_init=3.0, center_lr=0.1, stdev_lr=0.1, seed=0)
        >>> for _ in range(300):  # maximize -||x - (1, -2)||^2
        ...     x = pgpe.ask()
        ...     pgpe.tell(-((x - torch.tensor([1.0, -2.0])) ** 2).sum(-1))
        >>> torch.allclose(pgpe.center, torch.tensor([1.0, -2.0]), atol=0.1)
        True
    """

    def __init__(
        self,
        dim: int,
        popsize: int,
        *,
        center_init: float | torch.Tensor = 0.0,
        stdev_init: float | torch.Tensor = 1.0,
        center_lr: float = 0.1,
        stdev_lr: float = 0.1,
        betas: tuple[float, float] = (0.1, 0.999),
        lr_decay: float = 1.0,
        max_stdev_change: float = 0.2,
        min_stdev: float = 1e-6,
        fitness_shaping: FitnessShaping = "centered_ranking",
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.dim = check_positive_int("dim", dim)
        if check_positive_int("popsize", popsize) % 2:
            raise ValueError(f"popsize must be even (symmetric sampling), got {popsize}.")
        self.popsize = popsize
        check_memory_request("dim", dim, 8 * 6 * dim, "the search's state (float64 [6, dim])")
        check_memory_request(  # ask's codes and noise, tell's fitnesses and gradient terms
            "popsize",
            popsize,
            8 * popsize * (2 * dim + 4),
            "a generation's codes, noise and fitnesses (float64 [popsize, 2 dim + 4])",
        )
        center_lr = check_finite_float("center_lr", center_lr, positive=True)
        stdev_lr = check_finite_float("stdev_lr", stdev_lr, positive=True)
        max_stdev_change = check_finite_float("max_stdev_change", max_stdev_change, positive=True)
        min_stdev = check_finite_float("min_stdev", min_stdev, positive=True)
        if not 0 < check_finite_float("lr_decay", lr_decay) <= 1:
            raise ValueError(f"lr_decay must be in (0, 1], got {lr_decay!r}.")
        if not isinstance(betas, (tuple, list)) or len(betas) != 2:
            raise ValueError(f"betas must be a pair of floats in [0, 1), got {betas!r}.")
        for index, beta in enumerate(betas):
            if not 0 <= check_finite_float(f"betas[{index}]", beta) < 1:
                raise ValueError(f"betas[{index}] must be in [0, 1), got {beta!r}.")
        betas = (float(betas[0]), float(betas[1]))
        seed = check_seed("seed", seed)
        if fitness_shaping not in FITNESS_SHAPINGS:
            raise ValueError(
                f"fitness_shaping must be one of {FITNESS_SHAPINGS}, got {fitness_shaping!r}."
            )
        self.fitness_shaping = fitness_shaping
        self.max_stdev_change = max_stdev_change
        self.min_stdev = min_stdev
        center = self._vector("center_init", center_init)
        if not torch.isfinite(center).all():
            raise ValueError(f"center_init must be finite, got {center_init!r}.")
        self.center = nn.Parameter(center)
        stdev = self._vector("stdev_init", stdev_init)
        if not (torch.isfinite(stdev).all() and (stdev > 0).all()):
            raise ValueError(f"stdev_init must be finite and > 0, got {stdev_init!r}.")
        self.stdev = nn.Parameter(stdev)
        self.center_optimizer = torch.optim.Adam([self.center], lr=center_lr, betas=betas)
        self.stdev_optimizer = torch.optim.SGD([self.stdev], lr=stdev_lr)
        self.schedulers = [
            torch.optim.lr_scheduler.ExponentialLR(opt, gamma=lr_decay)
            for opt in (self.center_optimizer, self.stdev_optimizer)
        ]
        self.generator = torch.Generator().manual_seed(seed)
        self.generation = 0
        self._noise: torch.Tensor | None = None

    def _vector(self, name: str, value: float | torch.Tensor) -> torch.Tensor:
        if isinstance(value, (bool, str, bytes)):
            raise ValueError(f"{name} must be a float or a [{self.dim}] tensor, got {value!r}.")
        try:
            vector = torch.as_tensor(value, dtype=torch.float32).clone()
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(
                f"{name} must be a float or a [{self.dim}] tensor, got {value!r}."
            ) from None
        if vector.ndim == 0:
            vector = vector.expand(self.dim).clone()
        if vector.shape != (self.dim,):
            raise ValueError(f"{name} must be a float or a [{self.dim}] tensor, got {value!r}.")
        return vector

    def ask(self) -> torch.Tensor:
        """The next population ``[popsize, dim]``: rows ``2i, 2i + 1`` are ``mu +- eps_i``.

        Asking again before :meth:`tell` returns the same population.
        """
        if self._noise is None:
            noise = torch.randn(self.popsize // 2, self.dim, generator=self.generator)
            self._noise = noise * self.stdev.detach()
        center = self.center.detach()
        return torch.stack([center + self._noise, center - self._noise], dim=1).reshape(
            self.popsize, self.dim
        )

    def surrogate_loss(self, fitness: torch.Tensor) -> torch.Tensor:
        """A scalar whose gradient in ``(center, stdev)`` is minus the PGPE ascent directions.

        Args:
            fitness: ``[popsize]`` fitnesses of the last :meth:`ask`, in its order
                (any finite values: they are shaped in float64).

        Raises:
            ValueError: if ``fitness`` is not ``popsize`` finite values, or (with
                ``fitness_shaping="none"``) the raw fitnesses are so large that
                the update overflows float32.
        """
        if self._noise is None:
            raise RuntimeError("tell/surrogate_loss called before ask.")
        fitness = torch.as_tensor(fitness).detach().to("cpu", torch.float64)
        if fitness.shape != (self.popsize,) or not torch.isfinite(fitness).all():
            raise ValueError(
                f"fitness must be {self.popsize} finite values, got {list(fitness.shape)} "
                f"{fitness.tolist() if fitness.numel() <= 16 else ''}."
            )
        shaped = fitness_shaping(fitness, self.fitness_shaping).view(-1, 2)
        if self.fitness_shaping == "none":  # raw fitnesses: the estimate itself may not fit
            grad_center, grad_stdev = pgpe_gradients(
                self._noise.double(), shaped[:, 0], shaped[:, 1], self.stdev.detach().double()
            )
            # Adam squares the center's gradient in float32
            limit = torch.finfo(torch.float32).max
            if not (grad_center.abs().max() < limit**0.5 and grad_stdev.abs().max() < limit):
                raise ValueError(
                    f"fitness values up to {fitness.abs().max().item():.3g} make the "
                    "fitness_shaping='none' update overflow float32: rescale them, or use "
                    "fitness_shaping='centered_ranking' or 'normalize'."
                )
            grad_center, grad_stdev = grad_center.float(), grad_stdev.float()
        else:
            shaped = shaped.float()
            grad_center, grad_stdev = pgpe_gradients(
                self._noise, shaped[:, 0], shaped[:, 1], self.stdev.detach()
            )
        return -(grad_center @ self.center + grad_stdev @ self.stdev)

    def tell(self, fitness: torch.Tensor) -> None:
        """Update the center and stdev from the fitnesses of the last :meth:`ask`.

        Args:
            fitness: ``[popsize]`` fitnesses (higher is better).
        """
        self.update(self.surrogate_loss(fitness))

    def update(self, loss: torch.Tensor) -> None:
        """One PGPE step from :meth:`surrogate_loss` of the last :meth:`ask`'s fitnesses.

        Steps the center with its Adam, and ``stdev`` along its gradient within
        the relative cap and the floor, decays both learning rates and ends the
        generation (the next :meth:`ask` draws a new population). :meth:`tell`
        calls it; so does the ``OptimizationStepper`` of
        :class:`~torchrl_opc.trainers.PGPETrainer`, with the loss of
        :class:`~torchrl_opc.objectives.PGPELoss`.

        Args:
            loss: the scalar :meth:`surrogate_loss` (or a loss with its gradient).
        """
        self.center_optimizer.zero_grad()
        self.stdev_optimizer.zero_grad()
        loss.backward()
        self.center_optimizer.step()
        old_stdev = self.stdev.detach().clone()
        self.stdev_optimizer.step()
        self.center_optimizer.zero_grad()
        self.stdev_optimizer.zero_grad()
        with torch.no_grad():
            allowed = old_stdev * self.max_stdev_change
            stdev = self.stdev.clamp(old_stdev - allowed, old_stdev + allowed)
            self.stdev.copy_(stdev.clamp_min(self.min_stdev))
        for scheduler in self.schedulers:
            scheduler.step()
        self.generation += 1
        self._noise = None

    def get_extra_state(self) -> dict:
        """Optimizers, schedulers, generator, generation and pending noise.

        ``state_dict`` holds them beside ``center`` and ``stdev``.
        """
        return {
            "center_optimizer": self.center_optimizer.state_dict(),
            "stdev_optimizer": self.stdev_optimizer.state_dict(),
            "schedulers": [s.state_dict() for s in self.schedulers],
            "generator": self.generator.get_state(),
            "generation": self.generation,
            "noise": self._noise,
        }

    def _check_state(self, state_dict: dict, prefix: str = "") -> None:
        """Refuse a state whose weights are not finite or do not fit this optimizer."""
        for name, positive in (("center", False), ("stdev", True)):
            value = state_dict.get(prefix + name)
            if value is None:
                continue
            if (
                not isinstance(value, torch.Tensor)
                or value.shape != (self.dim,)
                or not value.is_floating_point()
                or not torch.isfinite(value).all()
                or (positive and not (value > 0).all())
            ):
                shown = (
                    f"{value.dtype} {list(value.shape)} {value.flatten()[:8].tolist()}"
                    if isinstance(value, torch.Tensor)
                    else type(value).__name__
                )
                raise ValueError(
                    f"the state's {prefix}{name} must be a finite [{self.dim}] float tensor"
                    f"{' > 0' if positive else ''}, got {shown}."
                )
        extra = state_dict.get(prefix + "_extra_state")
        if extra is not None:
            self._check_extra_state(extra, prefix)

    def _check_extra_state(self, state: object, prefix: str = "") -> None:
        where = f"the state's {prefix}_extra_state"
        keys = ("center_optimizer", "stdev_optimizer", "schedulers", "generator", "generation")
        if not isinstance(state, dict) or any(key not in state for key in keys):
            raise ValueError(f"{where} must be a dict with entries {keys}, got {type(state)}.")
        generation = state["generation"]
        if isinstance(generation, bool) or not isinstance(generation, int) or generation < 0:
            raise ValueError(f"{where}['generation'] must be an int >= 0, got {generation!r}.")
        generator = state["generator"]
        if not isinstance(generator, torch.Tensor) or generator.dtype != torch.uint8:
            raise ValueError(f"{where}['generator'] must be a uint8 tensor (a generator state).")
        noise = state.get("noise")
        if noise is not None and (
            not isinstance(noise, torch.Tensor) or noise.shape != (self.popsize // 2, self.dim)
        ):
            raise ValueError(
                f"{where}['noise'] must be None or a [{self.popsize // 2}, {self.dim}] tensor."
            )
        for name in ("center_optimizer", "stdev_optimizer"):
            groups = state[name].get("param_groups") if isinstance(state[name], dict) else None
            expected = [len(group["params"]) for group in getattr(self, name).param_groups]
            if (
                not isinstance(groups, list)
                or [
                    len(group.get("params", ())) if isinstance(group, dict) else None
                    for group in groups
                ]
                != expected
            ):
                raise ValueError(
                    f"{where}[{name!r}] is not a state of this optimizer: its parameter groups "
                    f"differ (expected {len(expected)} of sizes {expected})."
                )
        if not isinstance(state["schedulers"], (list, tuple)) or len(state["schedulers"]) != 2:
            raise ValueError(f"{where}['schedulers'] must hold two scheduler states.")
        found = find_non_finite(state)
        if found is not None:
            raise ValueError(f"{where}{found} holds NaN or infinite values.")

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ) -> None:
        """Check the state (finite weights, shapes) before anything is loaded from it."""
        self._check_state(state_dict, prefix)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    def set_extra_state(self, state: dict) -> None:
        """Restore :meth:`get_extra_state` (``load_state_dict`` calls it).

        After it, the next :meth:`ask` is the one the saved run would have made.

        Raises:
            ValueError: if the state is malformed or holds NaN or infinite values.
        """
        self._check_extra_state(state)
        self.center_optimizer.load_state_dict(state["center_optimizer"])
        self.stdev_optimizer.load_state_dict(state["stdev_optimizer"])
        for scheduler, sched_state in zip(self.schedulers, state["schedulers"], strict=True):
            scheduler.load_state_dict(sched_state)
        self.generator.set_state(state["generator"])
        self.generation = state["generation"]
        self._noise = state["noise"]


class PGPESet(nn.Module):
    """``S`` independent PGPE searches of one dimension, asked and told together.

    Each search is a :class:`PGPE` of its own (its Adam state, learning rates,
    decay, stdev cap and seed), held in :attr:`searches`; :attr:`center` and
    :attr:`stdev` stack them ``[S, dim]``, :meth:`ask` gives ``[S, popsize,
    dim]`` and :meth:`tell` takes ``[S, popsize]``. Search ``s`` of a set is
    the same floats as ``PGPE(**kwargs[s])`` asked and told alone: nothing is
    shared between searches. Searches that advance at their own pace (as in
    :class:`~torchrl_opc.collectors.SearchCollector`) are told one by one
    through ``searches[s].tell``.

    Args:
        searches: the searches, of one ``dim`` and ``popsize``.

    Examples:
        >>> import torch
        >>> from torchrl_opc.optim import PGPE, PGPESet
        >>> searches = PGPESet([PGPE(2, 8, center_lr=lr, seed=s) for s, lr in [(0, 0.1), (1, 0.2)]])
        >>> x = searches.ask()
        >>> x.shape
        torch.Size([2, 8, 2])
        >>> searches.tell(-(x**2).sum(-1))
        >>> searches.center.shape, [s.generation for s in searches.searches]
        (torch.Size([2, 2]), [1, 1])
    """

    def __init__(self, searches: list[PGPE]) -> None:
        super().__init__()
        if not isinstance(searches, (list, tuple)) or not searches:
            raise ValueError(f"searches must be a non-empty list of PGPE, got {searches!r}.")
        for index, search in enumerate(searches):
            if not isinstance(search, PGPE):
                raise TypeError(f"searches[{index}] must be a PGPE, got {type(search).__name__}.")
        shapes = {(search.dim, search.popsize) for search in searches}
        if len(shapes) != 1:
            raise ValueError(
                f"searches must share dim and popsize, got (dim, popsize) {sorted(shapes)}."
            )
        self.searches = nn.ModuleList(searches)
        self.dim, self.popsize = shapes.pop()

    def __len__(self) -> int:
        return len(self.searches)

    @property
    def center(self) -> torch.Tensor:
        """Centers ``[S, dim]`` (detached)."""
        return torch.stack([search.center.detach() for search in self.searches])

    @property
    def stdev(self) -> torch.Tensor:
        """Stdevs ``[S, dim]`` (detached)."""
        return torch.stack([search.stdev.detach() for search in self.searches])

    def ask(self) -> torch.Tensor:
        """Every search's next population, ``[S, popsize, dim]``."""
        return torch.stack([search.ask() for search in self.searches])

    def tell(self, fitness: torch.Tensor) -> None:
        """Update every search from its fitnesses ``[S, popsize]`` of the last :meth:`ask`."""
        fitness = torch.as_tensor(fitness)
        if fitness.shape != (len(self), self.popsize):
            raise ValueError(
                f"fitness must have shape [{len(self)}, {self.popsize}], got {list(fitness.shape)}."
            )
        for search, row in zip(self.searches, fitness, strict=True):
            search.tell(row)
