"""Deep RL baselines of the Q3 experiment: SAC, TD3 and DDPG from TorchRL (Sec. 5.3, App. E).

:func:`make_baseline_trainer` builds TorchRL's own trainer
(:class:`~torchrl.trainers.algorithms.SACTrainer`, ``TD3Trainer``, and for DDPG
the generic :class:`~torchrl.trainers.Trainer` with its replay-buffer and
target-update hooks) with TorchRL's losses, collector, replay buffer and target
updater, on one of the paper's envs and tasks. The actor has the shape of the
compressed policy: the env's fixed-bound normalizer (:func:`observation_norm`,
an ``ObservationNorm`` on the env), 2 x 32 ELU, ``tanh`` actions; the critics
are ``ValueOperator(MLP(...))``. SAC may explore by gSDE (:class:`SeedGSDE`,
App. E's SAC). The deterministic actor is evaluated by
:class:`~torchrl_opc.trainers.evaluation.SeededEvaluationHook` (the mean return
of the seeded evaluation episodes every method's curve is measured on; logged
as ``evaluation_return_mean``, kept in ``trainer.evaluation.curve``).

TorchRL 0.15 marks ``SACTrainer`` and ``TD3Trainer`` as prototypes; they are
used knowingly, and their prototype warning is not repeated here.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Sequence
from functools import partial
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import (
    NormalParamExtractor,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torch import nn
from torch.distributions import TanhTransform
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.envs import (
    Compose,
    ExplorationType,
    ObservationNorm,
    RewardSum,
    TransformedEnv,
    exploration_type,
    set_exploration_type,
)
from torchrl.modules import (
    MLP,
    AdditiveGaussianModule,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)
from torchrl.modules.models.exploration import gSDEModule  # not re-exported by TorchRL 0.15
from torchrl.modules.utils import inv_softplus
from torchrl.objectives import DDPGLoss, SACLoss, SoftUpdate, TD3Loss
from torchrl.record.loggers import Logger
from torchrl.trainers import (
    TargetNetUpdaterHook,
    Trainer,
)
from torchrl.trainers.algorithms import SACTrainer, TD3Trainer
from torchrl.trainers.trainers import DefaultOptimizationStepper

from torchrl_opc._checks import check_positive_int, check_seed
from torchrl_opc._progress import interactive, trainer_progress
from torchrl_opc._seeding import derive_seed, init_linear_layers_
from torchrl_opc.envs import make_env
from torchrl_opc.modules import PolicySpec
from torchrl_opc.trainers.evaluation import SeededEvaluationHook

__all__ = [
    "ALGORITHMS",
    "CRITIC_LAYERS",
    "GSDE_SIGMA_INIT",
    "NUM_QVALUE_NETS",
    "SeedGSDE",
    "SeedGSDENoise",
    "SeedLinear",
    "SeedReplayBuffer",
    "SeedSampler",
    "make_baseline_trainer",
    "observation_norm",
    "stacked_over_seeds",
]

ALGORITHMS = ("sac", "td3", "ddpg")

CRITIC_LAYERS = 2
"""Hidden layers of each critic (the common zoo critic: 2 x ``critic_cells`` ReLU)."""

NUM_QVALUE_NETS = 2
"""Critics of SAC and TD3 (clipped double Q); DDPG has one."""

_ROUNDED_RANDOM_FRAMES = r"init_random_frames \(\d+\) is not exactly a multiple"
_PROTOTYPE_TRAINER = r"(SAC|TD3)Trainer is an experimental/prototype feature"

GSDE_SIGMA_INIT = math.exp(-3.0)
"""Initial entries of SAC's gSDE ``sigma`` matrix: SB3's SAC default ``log_std_init = -3``."""

# keys of the seeds derived from ``seed`` (torchrl_opc._seeding.derive_seed)
_WEIGHTS_SEED, _REPLAY_SEED, _GSDE_SEED = 0, 1, 2
_GSDE_FEATURES, _GSDE_MEAN, _GSDE_NOISE = "gsde_features", "gsde_mean", "_eps_gSDE"


def observation_norm(spec: PolicySpec) -> ObservationNorm:
    """The paper policy's fixed normalizer as a TorchRL transform: state bounds onto ``[-1, 1]``.

    Same map as :meth:`~torchrl_opc.modules.PolicySpec.normalize`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.baselines import observation_norm
        >>> from torchrl_opc.modules import PolicySpec
        >>> spec = PolicySpec.for_env("mountain_car")
        >>> bounds = TensorDict(observation=torch.tensor([spec.obs_low, spec.obs_high]))
        >>> observation_norm(spec)(bounds)["observation"].tolist()
        [[-1.0, -1.0], [1.0, 1.0]]
    """
    low, high = torch.tensor(spec.obs_low), torch.tensor(spec.obs_high)
    return ObservationNorm(
        loc=(high + low) / 2,
        scale=(high - low) / 2,
        in_keys=["observation"],
        standard_normal=True,
    )


def _mlp(
    in_features: int,
    out_features: int,
    num_cells: list[int],
    activation_class: type[nn.Module],
    generator: torch.Generator,
    activate_last_layer: bool = False,
) -> MLP:
    """TorchRL's MLP with its weights drawn from ``generator``."""
    mlp = MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=num_cells,
        activation_class=activation_class,
        activate_last_layer=activate_last_layer,
    )
    return init_linear_layers_(mlp, generator)


def _critic(spec: PolicySpec, cells: int, generator: torch.Generator) -> ValueOperator:
    """``Q(s, a)`` on the normalized observation and the action (concatenated by the MLP)."""
    net = _mlp(spec.obs_dim + spec.action_dim, 1, [cells] * CRITIC_LAYERS, nn.ReLU, generator)
    return ValueOperator(net, in_keys=["observation", "action"])


class SeedLinear(nn.Module):
    """S linear layers at once: layer ``s`` maps entry ``s`` of the input's leading dimension.

    The layers' weights ``[S, out, in]`` and biases ``[S, out]`` are stacked
    parameters, and one call is one batched product (``torch.baddbmm``) over
    ``[S, *B, in]`` inputs. Each seed's gradient therefore comes from its own
    entries alone. Measured here (``benchmarks/README.md``): each seed's output
    equal to its own ``nn.Linear``'s; equal to ``torch.vmap`` of
    ``nn.functional.linear`` over the stacked parameters at the widths of Q3's
    networks (32 and 64 cells) and within ~1e-6 of it at 256, without vmap's
    per-call cost. Other BLAS kernels may round differently.

    Args:
        layers: one ``nn.Linear`` per seed, all of one shape.

    Examples:
        >>> import torch
        >>> from torchrl_opc.baselines import SeedLinear
        >>> layers = [torch.nn.Linear(3, 2) for _ in range(4)]
        >>> x = torch.randn(4, 5, 3)
        >>> y = SeedLinear(layers)(x)
        >>> y.shape, torch.allclose(y[1], layers[1](x[1]))
        (torch.Size([4, 5, 2]), True)
    """

    def __init__(self, layers: Sequence[nn.Linear]) -> None:
        super().__init__()
        if not layers or not all(isinstance(layer, nn.Linear) for layer in layers):
            raise TypeError(f"layers must be a non-empty sequence of nn.Linear, got {layers!r}.")
        shapes = {tuple(layer.weight.shape) for layer in layers}
        if len(shapes) != 1 or any(layer.bias is None for layer in layers):
            raise ValueError(
                f"layers must share one weight shape and have biases, got shapes {sorted(shapes)}."
            )
        self.weight = nn.Parameter(torch.stack([layer.weight.detach() for layer in layers]))
        self.bias = nn.Parameter(torch.stack([layer.bias.detach() for layer in layers]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x [S, *B, in]`` -> ``[S, *B, out]``: seed ``s``'s layer on ``x[s]``."""
        flat = x.reshape(x.shape[0], -1, x.shape[-1])
        out = torch.baddbmm(self.bias.unsqueeze(-2), flat, self.weight.transpose(-1, -2))
        return out.reshape(*x.shape[:-1], out.shape[-1])


def stacked_over_seeds(modules: Sequence[TensorDictModuleBase]) -> TensorDictModuleBase:
    """One module acting for S seeds at once: copy ``s`` has ``modules[s]``'s weights.

    ``modules[0]``'s structure with every ``nn.Linear`` replaced by a
    :class:`SeedLinear` of the seeds' layers at that place: its input carries
    a leading seed dimension, and entry ``s`` of it is seen by seed ``s``'s
    weights only (the layers between, activations and the like, act entry by
    entry; a module with parameters outside its linear layers is refused). It
    replaces tensordict's :class:`~tensordict.nn.EnsembleModule` (``torch.vmap``
    over parameters swapped in per call), whose per-call cost was the larger
    part of a small seed set's update (the floats: :class:`SeedLinear`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_opc.baselines import stacked_over_seeds
        >>> copies = [TensorDictModule(torch.nn.Linear(3, 1), ["x"], ["y"]) for _ in range(2)]
        >>> stacked = stacked_over_seeds(copies)
        >>> x = torch.randn(2, 5, 3)
        >>> y = stacked(TensorDict(x=x, batch_size=[2, 5]))["y"]
        >>> torch.allclose(y[1], copies[1](TensorDict(x=x[1], batch_size=[5]))["y"])
        True
    """
    if not modules:
        raise ValueError("modules must hold one module per seed, got none.")
    stacked = copy.deepcopy(modules[0])
    linear = [name for name, m in stacked.named_modules() if isinstance(m, nn.Linear)]
    if not linear:
        raise ValueError(f"modules must hold nn.Linear layers to stack, got {modules[0]!r}.")
    for name in linear:
        parent, _, child = name.rpartition(".")
        layers = [module.get_submodule(name) for module in modules]
        setattr(stacked.get_submodule(parent), child, SeedLinear(layers))
    shared = [
        name
        for name, module in stacked.named_modules()
        if not isinstance(module, SeedLinear)
        and any(True for _ in module.parameters(recurse=False))
    ]
    if shared:  # they would be one seed's, shared by all
        raise ValueError(f"modules must keep their parameters in nn.Linear layers, got {shared}.")
    return stacked


def _set_qvalue_copies(loss, copies: Sequence[TensorDictModuleBase]) -> None:
    """The loss's critic copies (and their targets): ``copies``' weights, not re-drawn ones.

    TorchRL's losses take the critic copies as one module expanded over copies
    (a list of seed-stacked modules is not supported); the copies' weights are
    then written in.
    """
    stacked = torch.stack([TensorDict.from_module(copy) for copy in copies]).data
    names = ("qvalue_network_params", "target_qvalue_network_params")
    if not hasattr(loss, names[0]):  # DDPG's one critic
        names, stacked = ("value_network_params", "target_value_network_params"), stacked[0]
    for name in names:
        getattr(loss, name).data.copy_(stacked)


class SeedSampler(Sampler):
    """TorchRL sampler of a seed-stacked replay buffer: each seed's batch from its own generator.

    The storage holds one entry per env step of the seed set (entry ``t``: every
    seed's transition ``t``, ``[S]``). A sample of ``batch_size`` is, for each
    seed ``s``, ``batch_size`` entries drawn uniformly with replacement from
    ``generators[s]`` as TorchRL's :class:`~torchrl.data.RandomSampler` draws
    them for a buffer of one seed (the same indices, hence the same
    transitions), returned as ``(entry, seed)`` index pairs, seed-major:
    ``S * batch_size`` transitions in all.

    Args:
        generators: one ``torch.Generator`` per seed, in the order of the seed dimension.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_opc.baselines import SeedSampler
        >>> sampler = SeedSampler([torch.Generator().manual_seed(s) for s in range(2)])
        >>> buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(8), sampler=sampler)
        >>> _ = buffer.extend(TensorDict(x=torch.arange(6.0).reshape(3, 2), batch_size=[3, 2]))
        >>> x = buffer.sample(4)["x"]  # entry t, seed s holds 2 t + s
        >>> x.shape, bool((x[:4] % 2 == 0).all() and (x[4:] % 2 == 1).all())
        (torch.Size([8]), True)
    """

    def __init__(self, generators: Sequence[torch.Generator]) -> None:
        super().__init__()
        if not generators or not all(isinstance(g, torch.Generator) for g in generators):
            raise TypeError(
                f"generators must be a non-empty sequence of torch.Generator, got {generators!r}."
            )
        self.generators = list(generators)

    def sample(self, storage, batch_size: int) -> tuple[tuple[torch.Tensor, torch.Tensor], dict]:
        """``S * batch_size`` ``(entry, seed)`` pairs, seed ``s``'s entries from its generator."""
        if len(storage) == 0:
            raise RuntimeError("Cannot sample from an empty storage.")
        entries = torch.cat(
            [torch.randint(0, len(storage), (batch_size,), generator=g) for g in self.generators]
        )
        seeds = torch.arange(len(self.generators)).repeat_interleave(batch_size)
        return (entries, seeds), {}

    def _empty(self) -> None:
        """Nothing to empty: the sampler keeps no state of the storage (as ``RandomSampler``)."""

    def dumps(self, path) -> None:
        """Nothing to save (as TorchRL's ``RandomSampler``)."""

    def loads(self, path) -> None:
        """Nothing to load (as TorchRL's ``RandomSampler``)."""

    def state_dict(self) -> dict:
        """Empty (as TorchRL's ``RandomSampler``: the generators are the caller's)."""
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        """Nothing to load (as TorchRL's ``RandomSampler``)."""


class SeedReplayBuffer:
    """Every seed's transitions in one TorchRL replay buffer, as trainer hooks.

    A collection ``[S, T]`` (one env slot per seed) is stored as ``T`` entries
    of ``[S]``; each seed's sample is drawn from its own generator
    (:class:`SeedSampler`), and a sample is ``[S, batch_size]``, row ``s``
    seed ``s``'s transitions only. Each seed sees the buffer it would have
    alone (of ``buffer_size`` transitions), in one sampling call for the set.
    Unlike TorchRL's ``ReplayBufferTrainer`` with ``flatten_tensordicts=True``
    (the previous version, one buffer per seed), it leaves the stored
    ``("next", "truncated")`` flags as collected (the losses' TD(0) targets
    read ``terminated`` only), and a sample's ``"index"`` holds the
    ``(entry, seed)`` pairs, ``[S, batch_size, 2]``.

    Args:
        buffer_size: transitions kept per seed.
        batch_size: each seed's sample size.
        generators: one ``torch.Generator`` per seed, in the order of the seed dimension.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.baselines import SeedReplayBuffer
        >>> gens = [torch.Generator().manual_seed(s) for s in range(2)]
        >>> buffer = SeedReplayBuffer(buffer_size=8, batch_size=4, generators=gens)
        >>> _ = buffer.extend(TensorDict(x=torch.arange(6.0).reshape(2, 3), batch_size=[2, 3]))
        >>> sample = buffer.sample(None)
        >>> sample.shape, bool((sample["x"][0] < 3).all() and (sample["x"][1] >= 3).all())
        (torch.Size([2, 4]), True)
    """

    def __init__(
        self, buffer_size: int, batch_size: int, generators: Sequence[torch.Generator]
    ) -> None:
        self.num_seeds = len(generators)
        self.replay_buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(check_positive_int("buffer_size", buffer_size)),
            sampler=SeedSampler(generators),
            batch_size=check_positive_int("batch_size", batch_size),
        )

    @property
    def write_count(self) -> int:
        """Transitions written per seed."""
        return self.replay_buffer.write_count

    @property
    def batch_size(self) -> int:
        """Each seed's sample size (TorchRL's update-to-data log is then per seed)."""
        return self.replay_buffer.batch_size

    def extend(self, batch: TensorDictBase) -> TensorDictBase:
        """Store ``batch [S, T]``, entry ``t`` every seed's step ``t`` (a ``pre_epoch`` hook)."""
        if batch.ndim != 2 or batch.shape[0] != self.num_seeds:
            raise ValueError(
                f"batch must be [{self.num_seeds}, T] (one row per seed), got {list(batch.shape)}."
            )
        self.replay_buffer.extend(batch.transpose(0, 1).cpu())
        return batch

    def sample(self, batch: TensorDictBase | None) -> TensorDictBase:
        """Each seed's sample, ``[S, batch_size]`` (a ``process_optim_batch`` hook)."""
        return self.replay_buffer.sample().reshape(self.num_seeds, -1)

    def register(self, trainer: Trainer) -> None:
        """Store at ``pre_epoch`` and sample at ``process_optim_batch`` of ``trainer``."""
        trainer.register_op("pre_epoch", self.extend)
        trainer.register_op("process_optim_batch", self.sample)


class _SeedMajor(TensorDictModuleBase):
    """A seed-stacked actor on an env of ``S * E`` slots: viewed as ``[S, E]`` (seed-major)."""

    def __init__(self, actor: TensorDictModuleBase, num_seeds: int) -> None:
        super().__init__()
        self.actor = actor
        self.num_seeds = num_seeds
        self.in_keys, self.out_keys = actor.in_keys, actor.out_keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.actor(tensordict.reshape(self.num_seeds, -1))
        return tensordict.update(out.reshape(tensordict.shape).select(*self.out_keys))


class SeedGSDE(TensorDictModuleBase):
    """TorchRL's gSDE (:class:`~torchrl.modules.gSDEModule`) for a seed-stacked SAC actor.

    Generalized state-dependent exploration (Raffin et al., 2022), as SB3's SAC
    uses it with ``use_sde=True``: the action is ``tanh(mu + (sigma * eps) @
    phi)``, with ``phi`` the actor's last hidden features (detached, SB3's
    ``learn_features=False``), ``sigma`` a learned ``[A, F]`` matrix and
    ``eps`` a standard normal ``[A, F]`` matrix held fixed between resamplings
    (:class:`SeedGSDENoise`); the policy's distribution, for SAC's loss, is
    ``TanhNormal(mu, sqrt((sigma * phi)^2 @ 1))``. One ``gSDEModule`` per seed
    runs after the seed ensemble, on seed ``s``'s slice of its outputs:
    ``gSDEModule`` branches on tensor values and cannot run inside
    ``torch.vmap``.

    Reads ``"gsde_mean"`` ``[S, *B, A]`` and ``"gsde_features"`` ``[S, *B, F]``
    and, when present, ``"_eps_gSDE"`` ``[S, *B, A, F]`` (absent: no noise, the
    loss's and the evaluation's case); writes ``"loc"``, ``"scale"`` and
    ``"action"``. The seeds' parameters are stacked in :attr:`params_td`
    (``[S]``), as :class:`SeedLinear` keeps its layers'.

    The action it writes is the gSDE action, which a ``ProbabilisticActor``
    over it keeps (the distribution is not sampled again when the key is
    already written): exploration comes from the noise matrices only, so an
    input without ``"_eps_gSDE"`` acts by ``tanh(mu)`` even in random mode
    (SAC's loss samples through ``get_dist``, unaffected). Unlike SB3, the mean
    is not clipped to ``[-2, 2]`` before the noise (SB3's ``clip_mean``): the
    actor keeps the compressed policy's shape.

    Args:
        num_seeds: ``S``.
        action_dim: ``A``.
        feature_dim: ``F``.
        sigma_init: initial entries of every seed's ``sigma``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.baselines import SeedGSDE
        >>> gsde = SeedGSDE(2, action_dim=1, feature_dim=4)
        >>> td = TensorDict(gsde_mean=torch.zeros(2, 5, 1), gsde_features=torch.ones(2, 5, 4))
        >>> out = gsde(td)
        >>> out["scale"].shape, bool((out["action"] == 0).all())  # no noise given: tanh(mu)
        (torch.Size([2, 5, 1]), True)
    """

    def __init__(
        self, num_seeds: int, action_dim: int, feature_dim: int, sigma_init: float = GSDE_SIGMA_INIT
    ) -> None:
        super().__init__()
        check_positive_int("num_seeds", num_seeds)
        log_sigma = inv_softplus(sigma_init)
        self.module = gSDEModule(
            action_dim, feature_dim, sigma_init=log_sigma, transform=TanhTransform()
        )
        self.module.log_sigma.data.fill_(log_sigma)
        # the seeds' parameters stacked, as SeedLinear keeps them (TorchRL's losses then
        # train these very tensors, which the collector's policy acts with)
        stacked = TensorDict.from_module(self.module).expand(num_seeds).clone()
        self.params_td = TensorDictParams(stacked)
        self.in_keys = [_GSDE_MEAN, _GSDE_FEATURES]
        self.out_keys = ["loc", "scale", "action"]

    @property
    def num_seeds(self) -> int:
        """``S``."""
        return self.params_td.batch_size[0]

    def sigma(self, seed: int) -> torch.Tensor:
        """Seed ``seed``'s ``[A, F]`` matrix ``sigma`` (gSDEModule's, clamped as it uses it)."""
        with self.params_td[seed].to_module(self.module):
            return self.module.sigma.clamp_max(self.module.scale_max)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write each seed's ``loc``, ``scale`` and ``action`` into ``tensordict``."""
        mean, features = tensordict[_GSDE_MEAN], tensordict[_GSDE_FEATURES].detach()
        noise = tensordict.get(_GSDE_NOISE, None)
        if noise is None:
            noise = mean.new_zeros(*features.shape[:-1], mean.shape[-1], features.shape[-1])
        outputs = []
        # no exploration type set: the mean, as a ProbabilisticActor's default interaction
        with set_exploration_type(exploration_type() or ExplorationType.DETERMINISTIC):
            for s in range(self.num_seeds):
                with self.params_td[s].to_module(self.module):
                    outputs.append(self.module(mean[s], features[s], noise[s])[:3])
        for key, values in zip(self.out_keys, zip(*outputs, strict=True), strict=True):
            tensordict.set(key, torch.stack(values))
        return tensordict


class SeedGSDENoise(TensorDictModuleBase):
    """The gSDE noise matrices of a seed-stacked collector: one per env slot, per seed.

    Writes ``"_eps_gSDE"`` ``[S, A, F]`` (the collector's env has one slot per
    seed) into its input. :meth:`resample` draws new matrices, seed ``s``'s
    from its own generator (seeded by the seed: a seed's noise does not depend
    on the set it trains in); SB3 resamples at the start of every collection
    (``sde_sample_freq=-1``), which :meth:`register` does at each TorchRL
    ``post_steps`` (before the next collection).

    Args:
        seeds: the seeds, in the order of the seed dimension.
        action_dim: ``A``.
        feature_dim: ``F``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.baselines import SeedGSDENoise
        >>> noise = SeedGSDENoise([3, 4], action_dim=1, feature_dim=4)
        >>> first = noise(TensorDict(batch_size=[2]))["_eps_gSDE"].clone()
        >>> noise.resample()
        >>> first.shape, bool((noise(TensorDict(batch_size=[2]))["_eps_gSDE"] != first).all())
        (torch.Size([2, 1, 4]), True)
    """

    def __init__(self, seeds: Sequence[int], action_dim: int, feature_dim: int) -> None:
        super().__init__()
        self.generators = [
            torch.Generator().manual_seed(derive_seed(s, _GSDE_SEED)) for s in _seeds(seeds)
        ]
        self.shape = (
            check_positive_int("action_dim", action_dim),
            check_positive_int("feature_dim", feature_dim),
        )
        self.in_keys, self.out_keys = [], [_GSDE_NOISE]
        self.resample()

    def resample(self) -> None:
        """Draw every seed's next noise matrix from its own generator."""
        self.noise = torch.stack([torch.randn(self.shape, generator=g) for g in self.generators])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the held noise matrices into ``tensordict`` (batch ``[S]``)."""
        if tensordict.batch_size != (len(self.generators),):
            raise ValueError(
                f"the gSDE noise is one matrix per seed's env slot: the collector's batch must be "
                f"[{len(self.generators)}], got {list(tensordict.batch_size)}."
            )
        return tensordict.set(_GSDE_NOISE, self.noise.to(tensordict.device))

    def register(self, trainer: Trainer) -> None:
        """Resample at every ``post_steps`` of ``trainer`` (after each collection's updates)."""
        trainer.register_op("post_steps", self.resample)


def _unsynced_trainer(
    *,
    target_net_updater: SoftUpdate,
    log_actions: bool,
    **kwargs,
) -> Trainer:
    """TorchRL's generic ``Trainer`` with its target-update hook: DDPG, and SAC with gSDE.

    TorchRL 0.15's ``DDPGTrainer`` and ``SACTrainer`` sync the collector's
    policy from the loss's actor by parameter names, which fails when the
    collector's policy is not the loss's actor module itself (DDPG's actor
    followed by its exploration noise, SAC's gSDE exploration: their names gain
    a prefix); here the collector runs in this process and shares the actor's
    parameters, so no sync is needed.
    """
    del log_actions
    trainer = Trainer(optimization_stepper=DefaultOptimizationStepper(), **kwargs)
    trainer.register_op("post_optim", TargetNetUpdaterHook(target_net_updater))
    return trainer


def _seeds(seed: int | Sequence[int]) -> list[int]:
    """``seed`` as a non-empty list of distinct seeds."""
    if isinstance(seed, int) and not isinstance(seed, bool):
        return [check_seed("seed", seed)]
    if isinstance(seed, str | bytes) or not isinstance(seed, Sequence) or not seed:
        raise TypeError(f"seed must be an int or a non-empty sequence of ints, got {seed!r}.")
    seeds = [check_seed("seed", s) for s in seed]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seed must not repeat a seed, got {list(seed)}.")
    return seeds


def _networks(
    algorithm: str,
    spec: PolicySpec,
    action_spec,
    critic_cells: int,
    seed: int,
    std: float,
    gsde: bool = False,
) -> tuple[list[TensorDictModule], TensorDictModuleBase]:
    """One seed's critics and actor network, weights from the seed's own generator."""
    weights = torch.Generator().manual_seed(derive_seed(seed, _WEIGHTS_SEED))
    qvalues = [
        _critic(spec, critic_cells, weights)
        for _ in range(1 if algorithm == "ddpg" else NUM_QVALUE_NETS)
    ]
    hidden = list(spec.hidden)
    if gsde:  # the hidden layers give gSDE's features, a linear head the mean (SB3's layout)
        body = _mlp(
            spec.obs_dim, hidden[-1], hidden[:-1], nn.ELU, weights, activate_last_layer=True
        )
        head = init_linear_layers_(nn.Linear(hidden[-1], spec.action_dim), weights)
        actor = TensorDictSequential(
            TensorDictModule(body, in_keys=["observation"], out_keys=[_GSDE_FEATURES]),
            TensorDictModule(head, in_keys=[_GSDE_FEATURES], out_keys=[_GSDE_MEAN]),
        )
    elif algorithm == "sac":
        actor = TensorDictModule(
            nn.Sequential(
                _mlp(spec.obs_dim, 2 * spec.action_dim, hidden, nn.ELU, weights),
                NormalParamExtractor(),
            ),
            in_keys=["observation"],
            out_keys=["loc", "scale"],
        )
    else:
        actor = TensorDictModule(
            nn.Sequential(_mlp(spec.obs_dim, spec.action_dim, hidden, nn.ELU, weights), nn.Tanh()),
            in_keys=["observation"],
            out_keys=["action"],
        )
    return qvalues, actor


def make_baseline_trainer(
    algorithm: Literal["sac", "td3", "ddpg"],
    env_name: str,
    task: str,
    *,
    total_frames: int,
    frames_per_batch: int = 32,
    optim_steps_per_batch: int = 32,
    init_random_frames: int = 1000,
    batch_size: int = 256,
    buffer_size: int = 50_000,
    lr: float = 3e-4,
    gamma: float = 0.99,
    tau: float = 0.01,
    alpha: float = 0.1,
    exploration_std: float = 0.5,
    critic_cells: int = 256,
    gsde: bool = False,
    eval_interval: int = 10,
    evaluation_episodes: int = 10,
    evaluation_seed: int = 0,
    logger: Logger | None = None,
    seed: int | Sequence[int] = 0,
    progress_bar: bool = True,
) -> Trainer:
    """A TorchRL trainer of a deep RL baseline on one of the paper's tasks, for one seed or many.

    Many seeds train at once as one computation (``seed=[0, 1, ...]``): the
    env has one slot per seed; the actor and critics are stacked over seeds
    (:func:`stacked_over_seeds`: every layer is one batched product over the
    seeds' stacked weights); each seed stores its own transitions in one replay
    buffer, sampled with its own generator (:class:`SeedReplayBuffer`); the
    loss averages over seeds and Adam's ``eps`` is divided by their number, so
    each seed's update is the one it would make alone (Adam is invariant to
    the gradient's scale but for ``eps``). ``total_frames``,
    ``frames_per_batch``, ``init_random_frames`` and ``eval_interval`` are per
    seed; ``trainer.evaluation.curves[s]`` is seed ``s``'s learning curve.
    What seeds share: TorchRL draws the random initial actions, SAC's action
    samples (in its loss, and while collecting without gSDE), TD3 / DDPG
    exploration noise and TD3's target smoothing from torch's global RNG, and
    the env draws its episodes' initial states from its own generator, over
    all seeds' slots at once: seeds get independent draws, but a seed's draws
    depend on the set it trains in (its run in a set is a different, equally
    valid run from its run alone). gSDE's noise matrices are each seed's own.

    Measured here (``benchmarks/bench_baselines.py``): 10 SAC seeds at once
    against one at a time, critics 2 x 32 and 2 x 256 (see
    ``benchmarks/README.md``); small critics gain most, since one seed's update
    is then mostly TorchRL's per-call overhead.

    Defaults follow App. E where it is specific (the APC settings for
    mountain_car and reacher: SAC entropy coefficient 0.1, soft update 0.01,
    train frequency 32 with 32 gradient steps, replay buffer 50,000; DDPG
    exploration noise 0.5 on reacher, 0.75 / 0.65 on mountain_car) and the
    common zoo values elsewhere (Adam 3e-4, batch 256, critics 2 x 256 ReLU).

    Args:
        algorithm: ``"sac"``, ``"td3"`` or ``"ddpg"``.
        env_name: the env.
        task: its task.
        total_frames: env steps of training.
        frames_per_batch: env steps per collection (the train frequency).
        optim_steps_per_batch: gradient steps per collection.
        init_random_frames: env steps of random actions before learning
            (TorchRL collects them in whole collections: rounded up to a
            multiple of ``frames_per_batch``).
        batch_size: replay batch size.
        buffer_size: replay buffer capacity.
        lr: Adam learning rate of all networks.
        gamma: discount.
        tau: soft target update coefficient.
        alpha: SAC's fixed entropy coefficient.
        exploration_std: Gaussian action noise of TD3 / DDPG.
        critic_cells: hidden units of the critics.
        gsde: SAC only: explore by TorchRL's gSDE (:class:`SeedGSDE`; App. E's
            SAC on mountain_car and reacher) instead of independent Gaussian
            samples: the actor's hidden layers give the features, its last
            layer the mean; ``sigma`` starts at :data:`GSDE_SIGMA_INIT`; the
            noise matrices are resampled at every collection (SB3's
            ``sde_sample_freq=-1``), from each seed's own generator.
        eval_interval: collections between evaluations of the deterministic actor
            (and one at the start).
        evaluation_episodes: the seeded evaluation episodes of each evaluation
            (initial states by ``evaluation_seed``: the same for every method).
        evaluation_seed: seed of the evaluation episodes.
        logger: a TorchRL logger (evaluations are logged as ``evaluation_return_mean``).
        seed: a seed, or a sequence of seeds trained at once. Each seed's
            weights are drawn from their own generator and its replay samples
            from another; the training env's generator is seeded by the seed
            (by the seeds together, for many).
        progress_bar: TorchRL's tqdm bar on a terminal (labelled), else a plain progress
            line every 30 s.

    Torch's global RNG is never seeded here, and what building the trainer
    draws from it is drawn in a fork (the caller's RNG is left as it was).
    TorchRL's parts
    draw from it while training (the random initial frames, SAC's action
    samples, TD3 / DDPG exploration noise and TD3's target smoothing): seed it
    (``torch.manual_seed``) before ``trainer.train()`` for a reproducible run,
    as ``sota-implementations/optimization`` does.

    Returns:
        The trainer; ``trainer.train()`` runs it; ``trainer.evaluation.curve``
        is its learning curve (``{"env_steps", "return_mean"}`` points).

    Examples:
        >>> import torch
        >>> from torchrl_opc.baselines import make_baseline_trainer
        >>> _ = torch.manual_seed(0)  # TorchRL's exploration draws from the global RNG
        >>> trainer = make_baseline_trainer(
        ...     "td3", "mountain_car", "standard", total_frames=64, init_random_frames=32,
        ...     batch_size=16, progress_bar=False,
        ... )
        >>> trainer.train()
        >>> trainer.collected_frames
        64
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {algorithm!r}.")
    if not isinstance(gsde, bool):
        raise TypeError(f"gsde must be a bool, got {type(gsde).__name__}.")
    if gsde and algorithm != "sac":
        raise ValueError(f"gsde is SAC's exploration: algorithm must be 'sac', got {algorithm!r}.")
    check_positive_int("total_frames", total_frames)
    seeds = _seeds(seed)
    num_seeds = len(seeds)
    # TorchRL's Collector (a trial forward of the exploration policy) and the envs draw from
    # torch's global RNG while being built: in a fork, so the caller's RNG is left as it was
    # (nothing they draw there outlives the construction)
    with torch.random.fork_rng(devices=[]):
        spec = PolicySpec.for_env(env_name)
        env = TransformedEnv(
            make_env(env_name, task, num_envs=num_seeds, seed=seeds[0]),
            Compose(observation_norm(spec), RewardSum(in_keys=["reward"], out_keys=["reward_sum"])),
        )
        action_spec = env.full_action_spec["action"][0]  # one slot's: the loss's
        networks = [
            _networks(algorithm, spec, action_spec, critic_cells, s, exploration_std, gsde)
            for s in seeds
        ]
        qvalues = [
            stacked_over_seeds([per_seed[0][q] for per_seed in networks])
            for q in range(len(networks[0][0]))
        ]
        actor_net = stacked_over_seeds([per_seed[1] for per_seed in networks])
        gsde_noise = None
        if algorithm == "sac":
            if gsde:
                features = spec.hidden[-1]
                actor_net = TensorDictSequential(
                    actor_net, SeedGSDE(num_seeds, spec.action_dim, features)
                )
                gsde_noise = SeedGSDENoise(seeds, spec.action_dim, features)
            actor = ProbabilisticActor(
                actor_net,
                in_keys=["loc", "scale"],
                spec=action_spec,
                distribution_class=TanhNormal,
                return_log_prob=True,
            )
            # with gSDE the collector acts by the held noise matrices, the loss by the Gaussian
            exploration = (
                actor if gsde_noise is None else TensorDictSequential(gsde_noise, actor_net)
            )
            loss = SACLoss(
                actor,
                qvalues[0],
                num_qvalue_nets=NUM_QVALUE_NETS,
                alpha_init=alpha,
                fixed_alpha=True,
            )
            trainer_cls = SACTrainer if gsde_noise is None else _unsynced_trainer
        else:
            actor = actor_net
            noise = AdditiveGaussianModule(
                env.full_action_spec["action"],  # every slot's
                sigma_init=exploration_std,
                sigma_end=exploration_std,
            )
            exploration = TensorDictSequential(actor, noise)
            if algorithm == "td3":
                loss = TD3Loss(
                    actor, qvalues[0], action_spec=action_spec, num_qvalue_nets=NUM_QVALUE_NETS
                )
                trainer_cls = partial(TD3Trainer, exploration_module=noise)
            else:
                loss = DDPGLoss(actor, qvalues[0])
                trainer_cls = _unsynced_trainer
        target_net_updater = SoftUpdate(loss, tau=tau)  # before the targets are written
        _set_qvalue_copies(loss, qvalues)
        loss.make_value_estimator(gamma=gamma)
        with warnings.catch_warnings():  # the rounding is documented above
            warnings.filterwarnings("ignore", _ROUNDED_RANDOM_FRAMES, UserWarning)
            collector = Collector(
                env,
                exploration,
                frames_per_batch=frames_per_batch * num_seeds,
                total_frames=total_frames * num_seeds,
                init_random_frames=init_random_frames * num_seeds,
                auto_register_policy_transforms=False,
            )
        collector.set_seed(seeds[0] if num_seeds == 1 else derive_seed(*seeds))
        buffers = SeedReplayBuffer(
            buffer_size,
            batch_size,
            [torch.Generator().manual_seed(derive_seed(s, _REPLAY_SEED)) for s in seeds],
        )
        with warnings.catch_warnings():  # chosen knowingly: see the module docstring
            warnings.filterwarnings("ignore", _PROTOTYPE_TRAINER, UserWarning)
            trainer = trainer_cls(
                collector=collector,
                total_frames=total_frames * num_seeds,
                frame_skip=1,
                optim_steps_per_batch=optim_steps_per_batch,
                loss_module=loss,
                # the loss is the mean over seeds: each seed's gradient is 1 / S of its own
                optimizer=torch.optim.Adam(loss.parameters(), lr=lr, eps=1e-8 / num_seeds),
                replay_buffer=None,  # the seeds' own buffers, registered below
                batch_size=batch_size,
                target_net_updater=target_net_updater,
                logger=logger,
                log_interval=frames_per_batch * num_seeds - 1,  # log after every collection
                progress_bar=progress_bar and interactive(),  # a log file gets plain lines
                log_actions=False,
            )
        buffers.register(trainer)
        if gsde_noise is not None:
            gsde_noise.register(trainer)
        trainer.replay_buffer = buffers  # what TorchRL's update-to-data log reads
        trainer_progress(
            trainer, f"{algorithm} {env_name} {task}", unit="env steps", enabled=progress_bar
        )
        episodes = check_positive_int("evaluation_episodes", evaluation_episodes)
        trainer.evaluation = SeededEvaluationHook(
            TransformedEnv(
                make_env(env_name, task, num_envs=episodes * num_seeds), observation_norm(spec)
            ),
            _SeedMajor(actor, num_seeds),
            interval=check_positive_int("eval_interval", eval_interval) * frames_per_batch,
            seed=evaluation_seed,
            num_seeds=num_seeds,
        )
        trainer.evaluation.register(trainer)
    return trainer
