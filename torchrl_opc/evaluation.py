"""The rollout yardstick of compression: what the reconstructed policies actually do.

A compression loss can be lowered without reproducing behavior (the importance
weights of eq. 1 score likelihoods, not visits), so every compression result is
judged here by rollouts, with no importance weight involved:

* :func:`rollout_policies`: deterministic episodes of a population, in memory,
  with initial states that depend on the seed and the population's size only
  (so two populations of the same size start from the same states);
* :func:`occupancy_divergences`: the mixture-occupancy KL in both directions and
  the mean per-policy occupancy KL between two sets of rollouts, by the
  two-sample k-NN estimator (:func:`~torchrl_opc.objectives.two_sample_knn_kl_divergence`);
* :func:`task_returns`: every policy's mean return on every task of the env;
* :func:`compression_yardstick`: rolls out original policies and their
  reconstructions from the same initial states and reports those divergences
  and the returns of both on every task of the env;
* :class:`CompressionYardstick`: the same on a fixed evaluation subset, as a
  callable of the autoencoder (what :class:`~torchrl_opc.trainers.CompressionTrainer`
  logs every ``yardstick_interval`` iterations);
* :func:`keep_fractions` and :class:`KeepMeasure`: the keep measure, whether a
  latent space holds the dataset's best behaviors: per task, the best policy's
  reconstructed return as a fraction of its own, and the best fraction among
  the reconstructions of the top ones.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_opc._checks import check_positive_int
from torchrl_opc._seeding import derive_seed
from torchrl_opc.collectors.rollouts import rollout_population
from torchrl_opc.data.trajectory_store import MASK_KEY
from torchrl_opc.envs import ENV_CLASSES, TASKS, make_env, task_reward
from torchrl_opc.modules.policy import PolicyPopulation, PolicySpec
from torchrl_opc.objectives.functional import two_sample_knn_kl_divergence

__all__ = [
    "CompressionYardstick",
    "KeepMeasure",
    "keep_fractions",
    "return_fraction",
    "box_grid",
    "latent_grid",
    "seeded_subset",
    "compression_yardstick",
    "occupancy_divergences",
    "rollout_policies",
    "task_returns",
]

MAX_SLOTS = 4096
"""Env slots stepped together by :func:`rollout_policies`."""


def rollout_policies(
    env_name: str, params: torch.Tensor, *, trajectories_per_policy: int = 5, seed: int = 0
) -> TensorDictBase:
    """Deterministic (mean-action) episodes of every policy of ``params``.

    Policies are rolled out ``MAX_SLOTS`` env slots at a time; the env of the
    ``c``-th group is seeded from ``(seed, c)``, so the initial states depend on
    the seed and the population's size only: two populations of the same size
    rolled out with the same seed start every trajectory from the same state.

    Args:
        env_name: the env.
        params: ``[M, num_params]`` flat policy parameters.
        trajectories_per_policy: episodes per policy.
        seed: seed of the initial states.

    Returns:
        ``[M, trajectories_per_policy, T]`` reward-free steps with
        ``("collector", "mask")``.

    Examples:
        >>> import torch
        >>> from torchrl_opc.evaluation import rollout_policies
        >>> from torchrl_opc.modules import PolicyPopulation, PolicySpec
        >>> spec = PolicySpec.for_env("reacher")
        >>> pop = PolicyPopulation.uniform(spec, 3, generator=torch.Generator().manual_seed(0))
        >>> rollout_policies("reacher", pop.params, trajectories_per_policy=2).batch_size
        torch.Size([3, 2, 50])
    """
    spec = PolicySpec.for_env(env_name)
    n = check_positive_int("trajectories_per_policy", trajectories_per_policy)
    if not isinstance(params, torch.Tensor) or params.ndim != 2 or not len(params):
        raise ValueError(
            f"params must be a [M >= 1, {spec.num_params}] tensor, "
            f"got {type(params).__name__} {list(getattr(params, 'shape', []))}."
        )
    population = PolicyPopulation(spec, params.detach())
    per_group = max(1, MAX_SLOTS // n)
    max_steps = ENV_CLASSES[env_name].MAX_STEPS
    groups = []
    for group, first in enumerate(range(0, len(population), per_group)):
        policies = population[first : first + per_group]
        env_seed = derive_seed(seed, group)
        env = make_env(env_name, num_envs=len(policies) * n, seed=env_seed)
        groups.append(rollout_population(env, policies, max_steps))
    return torch.cat(groups).view(len(population), n, -1)


def seeded_subset(params: torch.Tensor, num_policies: int, seed: int) -> torch.Tensor:
    """The first ``num_policies`` rows of a seeded random permutation of ``params``.

    The evaluation policies of a yardstick: the same seed gives the same subset.

    Examples:
        >>> import torch
        >>> from torchrl_opc.evaluation import seeded_subset
        >>> seeded_subset(torch.arange(10.0)[:, None], 3, seed=0).shape
        torch.Size([3, 1])
    """
    check_positive_int("num_policies", num_policies)
    order = torch.randperm(len(params), generator=torch.Generator().manual_seed(seed))
    return params[order[:num_policies]]


def _uniform_mixture(
    per_policy: list[torch.Tensor], max_particles: int, jitter: float, generator: torch.Generator
) -> torch.Tensor:
    """Samples of the jittered uniform mixture ``1/M sum_i d_i``: an equal share per policy.

    ``max_particles // M`` (at least 1) states are drawn with replacement from
    each policy's states and jittered independently, so a policy that stands for
    1,000 steps weighs as much as one that falls after 20.
    """
    share = max(1, max_particles // len(per_policy))
    drawn = torch.cat([x[torch.randint(len(x), (share,), generator=generator)] for x in per_policy])
    return drawn + jitter * torch.randn(drawn.shape, generator=generator, dtype=drawn.dtype)


def occupancy_divergences(
    original: TensorDictBase,
    reconstructed: TensorDictBase,
    spec: PolicySpec,
    *,
    k: int = 5,
    jitter: float = 0.01,
    max_particles: int = 20_000,
    seed: int = 0,
) -> TensorDict:
    """Occupancy KLs between two sets of rollouts, estimated from their states alone.

    The states are taken in the policies' normalized units (the bounds map to
    ``[-1, 1]``). Deterministic rollouts repeat states exactly (the shared
    initial states, saturated actions, cars at rest), which the k-NN estimator
    cannot take, so both sets are smoothed by an independent isotropic Gaussian
    jitter of std ``jitter``: the estimates are of KLs between the occupancies
    convolved with that kernel (never above the unsmoothed KL). With coupled
    rollouts (the same initial states) a near-perfect reconstruction's
    estimate can fall slightly below 0: compare values, do not read them as
    exact nats.

    Args:
        original: ``[M, n, T]`` rollouts of the original policies (with ``("collector", "mask")``).
        reconstructed: ``[M, n', T']`` rollouts of their reconstructions, same ``M``.
        spec: the policies' architecture (its normalizer).
        k: neighbor rank of the estimator (per policy it is capped by the
            number of states there are).
        jitter: std of the smoothing, in normalized state units.
        max_particles: states per set for the mixture KLs, an equal share of
            each policy's (drawn with replacement): the mixtures are the uniform
            mixtures of the policies' occupancies (``d_Psi``, Sec. 3), whatever
            their episode lengths.
        seed: seed of the jitter and the subsample.

    Returns:
        A ``TensorDict(batch_size=[])`` with ``kl_forward``
        (``KL(d_original || d_reconstructed)`` of the mixtures), ``kl_reverse``
        and ``kl_per_policy`` (the mean over policies of
        ``KL(d_theta_i || d_theta_hat_i)``), float64.
    """
    if original.shape[0] != reconstructed.shape[0]:
        raise ValueError(
            "original and reconstructed must hold the same policies, "
            f"got {original.shape[0]} and {reconstructed.shape[0]}."
        )
    if not isinstance(jitter, float | int) or not jitter > 0:
        raise ValueError(f"jitter must be a float > 0, got {jitter!r}.")
    check_positive_int("max_particles", max_particles)
    generator = torch.Generator().manual_seed(seed)

    def states(rollouts: TensorDictBase) -> list[torch.Tensor]:
        return [
            spec.normalize(policy["observation"][policy[MASK_KEY]].to(torch.float64))
            for policy in rollouts.unbind(0)
        ]

    def jittered(x: torch.Tensor) -> torch.Tensor:
        return x + jitter * torch.randn(x.shape, generator=generator, dtype=x.dtype)

    states_p, states_q = states(original), states(reconstructed)
    p = _uniform_mixture(states_p, max_particles, jitter, generator)
    q = _uniform_mixture(states_q, max_particles, jitter, generator)
    per_p, per_q = [jittered(x) for x in states_p], [jittered(y) for y in states_q]
    per_policy = []
    for x, y in zip(per_p, per_q, strict=True):
        rank = min(k, len(x) - 1, len(y))
        if rank >= 1:
            per_policy.append(two_sample_knn_kl_divergence(x, y, rank))
    return TensorDict(
        kl_forward=two_sample_knn_kl_divergence(p, q, min(k, len(p) - 1, len(q))),
        kl_reverse=two_sample_knn_kl_divergence(q, p, min(k, len(q) - 1, len(p))),
        kl_per_policy=torch.stack(per_policy).mean() if per_policy else torch.tensor(math.nan),
        batch_size=[],
    )


def task_returns(env_name: str, rollouts: TensorDictBase) -> TensorDict:
    """The mean return of every policy on every task of the env.

    Args:
        env_name: the env.
        rollouts: ``[M, n, T]`` reward-free steps with ``("collector", "mask")`` (e.g. from
            :func:`rollout_policies`).

    Returns:
        A ``TensorDict`` of batch size ``[M]``, one ``[M]`` entry per task: the
        return averaged over each policy's ``n`` episodes.
    """
    returns = {}
    for task in TASKS[env_name]:
        reward = task_reward(env_name, task, rollouts).squeeze(-1)
        returns[task] = (reward * rollouts[MASK_KEY]).sum(-1).mean(-1)
    return TensorDict(returns, batch_size=rollouts.shape[:1])


def return_fraction(returns: torch.Tensor, best: torch.Tensor) -> torch.Tensor:
    """``returns`` as a fraction of ``best``: ``1 - (best - returns) / |best|``.

    ``returns / best`` when ``best > 0``; for a negative ``best`` a return 10 %
    of its size below it is 0.9 as well (Q3's "90 % of the best"). NaN where
    ``best`` is 0.

    Examples:
        >>> import torch
        >>> from torchrl_opc.evaluation import return_fraction
        >>> return_fraction(torch.tensor([45.0, -11.0]), torch.tensor([50.0, -10.0])).tolist()
        [0.9, 0.9]
    """
    best = best.to(torch.float64)
    fraction = 1 - (best - returns.to(torch.float64)) / best.abs()
    return torch.where(best == 0, torch.full_like(fraction, math.nan), fraction)


def keep_fractions(
    returns_original: TensorDictBase, returns_reconstructed: TensorDictBase, *, top: int = 10
) -> TensorDict:
    """The keep measure: do the reconstructions hold the originals' best behaviors?

    Per task of the ``[M]`` returns (one entry per task, e.g. :func:`task_returns`
    of originals and of their reconstructions from the same initial states):
    the best original policy, its reconstruction's return as a fraction of the
    best return (:func:`return_fraction`), and the best fraction among the
    reconstructions of the ``top`` best originals.

    Args:
        returns_original: ``[M]`` per-task returns of the original policies.
        returns_reconstructed: ``[M]`` per-task returns of their reconstructions.
        top: how many of the best originals of each task ``keep_top`` looks at.

    Returns:
        A ``TensorDict(batch_size=[])`` of per-task float64 scalars:
        ``("best_original", task)``, ``("best_reconstructed", task)`` (the
        reconstruction of that best policy), ``("keep_best", task)`` (its
        fraction) and ``("keep_top", task)`` (the largest fraction among the
        ``top``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.evaluation import keep_fractions
        >>> original = TensorDict(run=torch.tensor([10.0, 40.0, 20.0]), batch_size=[3])
        >>> reconstructed = TensorDict(run=torch.tensor([9.0, 20.0, 38.0]), batch_size=[3])
        >>> kept = keep_fractions(original, reconstructed, top=2)
        >>> kept["keep_best", "run"].item(), kept["keep_top", "run"].item()
        (0.5, 0.95)
    """
    top = check_positive_int("top", top)
    if returns_original.batch_size != returns_reconstructed.batch_size or (
        set(returns_original.keys()) != set(returns_reconstructed.keys())
    ):
        raise ValueError(
            "returns_original and returns_reconstructed must hold the same policies and tasks, "
            f"got {list(returns_original.batch_size)} {sorted(returns_original.keys())} and "
            f"{list(returns_reconstructed.batch_size)} {sorted(returns_reconstructed.keys())}."
        )
    out = {name: {} for name in ("best_original", "best_reconstructed", "keep_best", "keep_top")}
    for task in returns_original.keys():
        original = returns_original[task].to(torch.float64)
        reconstructed = returns_reconstructed[task].to(torch.float64)
        ranked = original.topk(min(top, len(original))).indices
        best = original[ranked[0]]
        fractions = return_fraction(reconstructed[ranked], best)
        out["best_original"][task] = best
        out["best_reconstructed"][task] = reconstructed[ranked[0]]
        out["keep_best"][task] = fractions[0]
        out["keep_top"][task] = fractions.max()
    return TensorDict(out, batch_size=[])


def compression_yardstick(
    env_name: str,
    original: torch.Tensor,
    reconstructed: torch.Tensor,
    *,
    trajectories_per_policy: int = 5,
    seed: int = 0,
    k: int = 5,
    jitter: float = 0.01,
    max_particles: int = 20_000,
) -> TensorDict:
    """Judge a reconstruction by rollouts: occupancy KLs and task returns.

    The original policies and their reconstructions are rolled out with their
    deterministic actions from the same initial states
    (:func:`rollout_policies` with one seed), and compared by
    :func:`occupancy_divergences` and by their returns on every task of the env.

    Args:
        env_name: the env.
        original: ``[M, num_params]`` parameters of the original policies.
        reconstructed: ``[M, num_params]`` their reconstructions (e.g.
            ``autoencoder(original)``).
        trajectories_per_policy: episodes per policy.
        seed: seed of the initial states and of the estimator's jitter.
        k: see :func:`occupancy_divergences`.
        jitter: see :func:`occupancy_divergences`.
        max_particles: see :func:`occupancy_divergences`.

    Returns:
        A ``TensorDict(batch_size=[])``: ``kl_forward``, ``kl_reverse``,
        ``kl_per_policy`` (lower is better), and per task ``("return_original",
        task)`` and ``("return_reconstructed", task)`` (means over policies),
        ``("return_error", task)``, the mean over policies of
        ``|R(theta_i) - R(theta_hat_i)|``, and the keep measure of these
        policies (:func:`keep_fractions`: ``best_original``,
        ``best_reconstructed``, ``keep_best``, ``keep_top``, per task).

    Examples:
        >>> import torch
        >>> from torchrl_opc.evaluation import compression_yardstick
        >>> from torchrl_opc.modules import PolicyPopulation, PolicySpec
        >>> spec = PolicySpec.for_env("reacher")
        >>> gen = torch.Generator().manual_seed(0)
        >>> params = PolicyPopulation.uniform(spec, 8, generator=gen).params
        >>> exact = compression_yardstick("reacher", params, params, trajectories_per_policy=2)
        >>> exact["return_error", "speed"].item()  # the same policies from the same states
        0.0
        >>> zero = params.clone()
        >>> zero[:, :-66] = 0  # every weight but the log-std head's: other behavior
        >>> worse = compression_yardstick("reacher", params, zero, trajectories_per_policy=2)
        >>> bool(worse["kl_forward"] > exact["kl_forward"] + 1)
        True
    """
    if not isinstance(reconstructed, torch.Tensor) or reconstructed.shape != original.shape:
        raise ValueError(
            f"reconstructed must be a tensor of the shape of original {list(original.shape)}, "
            f"got {list(getattr(reconstructed, 'shape', []))}."
        )
    rollouts_p = rollout_policies(
        env_name, original, trajectories_per_policy=trajectories_per_policy, seed=seed
    )
    return _judge(
        env_name,
        rollouts_p,
        reconstructed,
        trajectories_per_policy=trajectories_per_policy,
        seed=seed,
        k=k,
        jitter=jitter,
        max_particles=max_particles,
    )


def _judge(
    env_name: str,
    rollouts_p: TensorDictBase,
    reconstructed: torch.Tensor,
    *,
    trajectories_per_policy: int,
    seed: int,
    k: int = 5,
    jitter: float = 0.01,
    max_particles: int = 20_000,
) -> TensorDict:
    """:func:`compression_yardstick` given the originals' rollouts (of the same seed)."""
    rollouts_q = rollout_policies(
        env_name, reconstructed, trajectories_per_policy=trajectories_per_policy, seed=seed
    )
    spec = PolicySpec.for_env(env_name)
    out = occupancy_divergences(
        rollouts_p, rollouts_q, spec, k=k, jitter=jitter, max_particles=max_particles, seed=seed
    )
    returns_p, returns_q = task_returns(env_name, rollouts_p), task_returns(env_name, rollouts_q)
    out["return_original"] = returns_p.to(torch.float64).mean(0)
    out["return_reconstructed"] = returns_q.to(torch.float64).mean(0)
    out["return_error"] = (returns_p - returns_q).abs().to(torch.float64).mean(0)
    out.update(keep_fractions(returns_p, returns_q))
    return out


class CompressionYardstick:
    """:func:`compression_yardstick` of an autoencoder on a fixed set of policies.

    Args:
        env_name: the env.
        params: ``[M, num_params]`` the evaluation policies (e.g. a seeded
            subset of the dataset, or held-out policies).

    Keyword Args:
        trajectories_per_policy: episodes per policy.
        seed: seed of the initial states and the estimator's jitter.
        **kwargs: forwarded to :func:`compression_yardstick`.

    Examples:
        >>> import torch
        >>> from torchrl_opc.evaluation import CompressionYardstick
        >>> from torchrl_opc.modules import PolicyAutoencoder, PolicyPopulation, PolicySpec
        >>> spec = PolicySpec.for_env("mountain_car")
        >>> gen = torch.Generator().manual_seed(0)
        >>> params = PolicyPopulation.uniform(spec, 6, generator=gen).params
        >>> yardstick = CompressionYardstick("mountain_car", params, trajectories_per_policy=1)
        >>> out = yardstick(PolicyAutoencoder.from_dataset(params, latent_dim=2))
        >>> sorted(out.keys())  # doctest: +NORMALIZE_WHITESPACE
        ['best_original', 'best_reconstructed', 'keep_best', 'keep_top', 'kl_forward',
         'kl_per_policy', 'kl_reverse', 'return_error', 'return_original',
         'return_reconstructed']
    """

    def __init__(
        self,
        env_name: str,
        params: torch.Tensor,
        *,
        trajectories_per_policy: int = 5,
        seed: int = 0,
        **kwargs,
    ) -> None:
        self.env_name = env_name
        self.params = params.detach()
        self.trajectories_per_policy = trajectories_per_policy
        self.seed = seed
        self.kwargs = kwargs
        self._original_rollouts: TensorDictBase | None = None  # the same at every call

    @classmethod
    def on_subset(
        cls,
        env_name: str,
        params: torch.Tensor,
        num_policies: int,
        *,
        subset_seed: int,
        **kwargs,
    ) -> CompressionYardstick:
        """The yardstick on :func:`seeded_subset` ``(params, num_policies, subset_seed)``."""
        return cls(env_name, seeded_subset(params, num_policies, subset_seed), **kwargs)

    def __call__(self, autoencoder: nn.Module) -> TensorDict:
        """The yardstick of ``autoencoder``'s reconstructions of the evaluation policies."""
        with torch.no_grad():
            reconstructed = autoencoder(self.params)
        if reconstructed.shape != self.params.shape:
            raise ValueError(
                f"the autoencoder must reconstruct [{', '.join(map(str, self.params.shape))}] "
                f"parameters, got {list(reconstructed.shape)}."
            )
        if self._original_rollouts is None:  # the originals roll out once, not at every call
            self._original_rollouts = rollout_policies(
                self.env_name,
                self.params,
                trajectories_per_policy=self.trajectories_per_policy,
                seed=self.seed,
            )
        return _judge(
            self.env_name,
            self._original_rollouts,
            reconstructed,
            trajectories_per_policy=self.trajectories_per_policy,
            seed=self.seed,
            **self.kwargs,
        )


class KeepMeasure:
    """Does a latent space hold the dataset's best behaviors? The keep measure on a dataset.

    Every policy of ``params`` is rolled out once (``trajectories_per_policy``
    deterministic episodes, :func:`rollout_policies` with ``seed``) to rank
    them on every task; each call then rolls out the ``top`` best of each task
    and their reconstructions by the autoencoder from the same initial states
    (the originals once, at the first call), and reports :func:`keep_fractions`
    of each task's own ``top``. A yardstick on a seeded subset seldom holds a
    task's best policy: this one always does.

    Args:
        env_name: the env.
        params: ``[D, num_params]`` the dataset (e.g. the curated policies).

    Keyword Args:
        top: the best policies per task whose reconstructions are judged.
        trajectories_per_policy: episodes per policy, for the ranking and the
            measure alike.
        seed: seed of the initial states.

    Examples:
        >>> import torch
        >>> from torchrl_opc.evaluation import KeepMeasure
        >>> from torchrl_opc.modules import PolicyAutoencoder, PolicyPopulation, PolicySpec
        >>> spec = PolicySpec.for_env("reacher")
        >>> gen = torch.Generator().manual_seed(0)
        >>> params = PolicyPopulation.uniform(spec, 12, generator=gen).params
        >>> keep = KeepMeasure("reacher", params, top=3, trajectories_per_policy=2)
        >>> sorted(keep.top_indices)
        ['c-clockwise', 'clockwise', 'radial', 'speed']
        >>> exact = keep(torch.nn.Identity())  # a perfect reconstruction keeps everything
        >>> exact["keep_best", "clockwise"].item(), exact["keep_top", "clockwise"].item()
        (1.0, 1.0)
    """

    def __init__(
        self,
        env_name: str,
        params: torch.Tensor,
        *,
        top: int = 10,
        trajectories_per_policy: int = 5,
        seed: int = 0,
    ) -> None:
        self.env_name = env_name
        self.params = params.detach()
        self.top = check_positive_int("top", top)
        self.trajectories_per_policy = check_positive_int(
            "trajectories_per_policy", trajectories_per_policy
        )
        self.seed = seed
        ranking = self._returns(self.params)
        self.top_indices = {
            task: ranking[task].topk(min(self.top, len(self.params))).indices
            for task in ranking.keys()
        }
        """Per task, the dataset indices of its ``top`` best policies, best first."""
        self._judged = torch.cat(list(self.top_indices.values())).unique()  # sorted
        self._original: TensorDictBase | None = None  # their returns, the same at every call

    def _returns(self, params: torch.Tensor) -> TensorDictBase:
        rollouts = rollout_policies(
            self.env_name,
            params,
            trajectories_per_policy=self.trajectories_per_policy,
            seed=self.seed,
        )
        return task_returns(self.env_name, rollouts)

    def __call__(self, autoencoder: nn.Module) -> TensorDict:
        """:func:`keep_fractions` of each task's ``top`` best policies and their reconstructions."""
        params = self.params[self._judged]
        with torch.no_grad():
            reconstructed = autoencoder(params)
        if reconstructed.shape != params.shape:
            raise ValueError(
                f"the autoencoder must reconstruct [{', '.join(map(str, params.shape))}] "
                f"parameters, got {list(reconstructed.shape)}."
            )
        if self._original is None:
            self._original = self._returns(params)
        returns_q = self._returns(reconstructed)
        out = []
        for task, indices in self.top_indices.items():
            rows = torch.searchsorted(self._judged, indices)  # positions among the judged
            original = self._original.select(task)[rows]
            out.append(keep_fractions(original, returns_q.select(task)[rows], top=self.top))
        return _merge(out)


def _merge(parts: list[TensorDict]) -> TensorDict:
    """The per-task entries of several :func:`keep_fractions` outputs in one ``TensorDict``."""
    merged = parts[0].clone()
    for part in parts[1:]:
        merged.update(part)
    return merged


def latent_grid(
    encoded: torch.Tensor, size: int, quantiles: tuple[float, float] = (0.0, 1.0)
) -> tuple[torch.Tensor, torch.Tensor]:
    """A uniform grid of ``size`` cells per coordinate over a box of the encoded codes ``[D, d]``.

    The box spans the ``quantiles`` of each coordinate (``(0, 1)``: min to max):
    the latent maps of Q2 and the quickstart decode and roll out its codes.

    Args:
        encoded: ``[D, d]`` codes of a dataset.
        size: cells per coordinate.
        quantiles: the box's quantiles of each coordinate.

    Returns:
        ``[size ** d, d]`` codes (row-major: the first latent coordinate is the
        slowest index) and the ``[d, 2]`` box ``[[low_0, high_0], [low_1, high_1], ...]``.

    Examples:
        >>> import torch
        >>> from torchrl_opc.evaluation import latent_grid
        >>> codes, box = latent_grid(torch.tensor([[0.0, -1.0], [2.0, 1.0]]), 3)
        >>> codes[:4].tolist(), box.tolist()
        ([[0.0, -1.0], [0.0, 0.0], [0.0, 1.0], [1.0, -1.0]], [[0.0, 2.0], [-1.0, 1.0]])
        >>> latent_grid(torch.rand(10, 3), 4)[0].shape
        torch.Size([64, 3])
    """
    if encoded.ndim != 2 or encoded.shape[1] < 1:
        raise ValueError(f"the grid needs codes [D, d], got {list(encoded.shape)}.")
    box = torch.quantile(encoded.double(), torch.tensor(quantiles, dtype=torch.float64), dim=0)
    box = box.T.to(encoded.dtype)  # [d coordinates, (low, high)]
    return box_grid(box, size), box


def box_grid(box: torch.Tensor, size: int) -> torch.Tensor:
    """The ``[size ** d, d]`` cells of a uniform grid over the ``[d, 2]`` box ``box``.

    Row-major: the first coordinate is the slowest index; each coordinate runs from
    its low to its high end in ``size`` steps (the grid of :func:`latent_grid`).

    Args:
        box: ``[d, 2]`` low and high end of each coordinate.
        size: cells per coordinate.

    Returns:
        The ``[size ** d, d]`` cells, in ``box``'s dtype.

    Examples:
        >>> import torch
        >>> from torchrl_opc.evaluation import box_grid
        >>> box_grid(torch.tensor([[0.0, 1.0], [-1.0, 1.0]]), 2).tolist()
        [[0.0, -1.0], [0.0, 1.0], [1.0, -1.0], [1.0, 1.0]]
    """
    if box.ndim != 2 or box.shape[1] != 2:
        raise ValueError(f"box must be [d, 2] (low, high per coordinate), got {list(box.shape)}.")
    check_positive_int("size", size)
    axes = [torch.linspace(low, high, size, dtype=box.dtype) for low, high in box.tolist()]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, box.shape[0])
