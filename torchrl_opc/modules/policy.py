"""The paper's policy network (App. E) and populations of them evaluated at once.

A policy is a fixed normalization layer (the env's state bounds mapped to
``[-1, 1]``), two hidden layers of 32 units with ELU, a mean head squashed by
``tanh`` and a state-dependent log-std head read from the last hidden layer.
Its parameters are one flat vector laid out exactly as
``torch.nn.utils.parameters_to_vector(PolicyMLP(spec).parameters())``, so a
population of ``M`` policies is one ``[M, P]`` tensor: the form the
autoencoder consumes and produces.
"""

from __future__ import annotations

import functools
import importlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.distributions import Independent, Normal
from torchrl.envs.utils import step_mdp

from torchrl_opc._checks import check_memory_request, check_positive_int

if TYPE_CHECKING:
    from torchrl.envs import EnvBase

__all__ = ["PolicyMLP", "PolicyPopulation", "PolicySpec", "pilot_bounds"]

# The pilot rollout that sets the bounds of envs without finite observation bounds.
PILOT_SLOTS = 32  # a quarter random actions, the rest random policies
PILOT_SEED = 0
PILOT_QUANTILES = (0.01, 0.99)
PILOT_STEPS = 500  # each slot's episode, cut at the env's max_steps if shorter


@dataclass(frozen=True)
class PolicySpec:
    """Architecture of the paper's policy for one env (App. E, "Policy Networks").

    Args:
        obs_low: lower state bounds; the normalization layer maps them to -1.
        obs_high: upper state bounds; mapped to +1.
        action_dim: number of action dimensions.
        hidden: sizes of the hidden layers (ELU after each).
        log_std_min: lower bound of the log standard deviation.
        log_std_max: upper bound of the log standard deviation. The log-std
            head's output ``x`` becomes
            ``log_std_min + (log_std_max - log_std_min) * (tanh(x) + 1) / 2``:
            random weights in ``U(-2.5, 2.5)`` give head outputs in the tens, and
            this smooth squashing keeps every likelihood finite and every
            gradient defined.

    Examples:
        >>> from torchrl_opc.modules import PolicySpec
        >>> PolicySpec.for_env("hopper").num_params
        1638
    """

    obs_low: tuple[float, ...]
    obs_high: tuple[float, ...]
    action_dim: int
    hidden: tuple[int, ...] = (32, 32)
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    def __post_init__(self) -> None:
        for name in ("obs_low", "obs_high"):
            bounds = getattr(self, name)
            if not isinstance(bounds, tuple | list) or not bounds:
                raise ValueError(f"{name} must be a non-empty sequence of floats, got {bounds!r}.")
            if any(
                isinstance(b, bool) or not isinstance(b, int | float) or not math.isfinite(b)
                for b in bounds
            ):
                raise ValueError(f"{name} must hold finite floats, got {bounds!r}.")
        if len(self.obs_low) != len(self.obs_high):
            raise ValueError(
                f"obs_low and obs_high must have the same length, got {len(self.obs_low)} "
                f"and {len(self.obs_high)}."
            )
        if any(hi <= lo for lo, hi in zip(self.obs_low, self.obs_high, strict=True)):
            raise ValueError(f"obs_high must exceed obs_low, got {self.obs_low}, {self.obs_high}.")
        check_positive_int("action_dim", self.action_dim)
        if not isinstance(self.hidden, tuple | list) or not self.hidden:
            raise ValueError(f"hidden must be a non-empty sequence of ints, got {self.hidden!r}.")
        for size in self.hidden:
            check_positive_int("hidden sizes", size)
        for name in ("log_std_min", "log_std_max"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a float, got {value!r}.")
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}.")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(
                f"log_std_min must be below log_std_max, got {self.log_std_min} and "
                f"{self.log_std_max}."
            )

    @classmethod
    def for_env(cls, env: str | EnvBase) -> PolicySpec:
        """The paper's policy for an env (App. E), from its name or the env itself.

        * The paper's envs (``"mountain_car"``, ``"reacher"``, ``"hopper"``):
          the paper's state bounds (1,218 / 1,412 / 1,638 parameters).
        * Any other env: the observation and action dimensions from its specs.
          The normalizer's bounds are the observation spec's where they are
          finite; the others come from a pilot rollout (:func:`pilot_bounds`:
          random actions, then random policies of the paper's initialization,
          robust quantiles of the visited states, rounded outwards), seeded, so
          every call (every stage, every process) gets the same bounds, which
          the returned spec then holds (``dataclasses.asdict(spec)`` stores
          them). A name's spec is computed once per process; for a name the
          pilot runs on ``make_env(name, num_envs=32, seed=0)``.

        Args:
            env: an env name accepted by :func:`torchrl_opc.envs.make_env`, or a
                TorchRL env (batched or not) with a flat float ``"observation"``
                and actions bounded in ``[-1, 1]`` (an env given by instance is
                reset and stepped by the pilot).

        Raises:
            TypeError: for discrete actions, or ``env`` neither a name nor an env.
            ValueError: for image observations, unbounded actions, action bounds
                other than ``[-1, 1]`` (the policies' ``tanh`` range: build the
                env with ``make_env``, which maps its bounds onto it) or an
                unknown name.

        Examples:
            >>> from torchrl_opc.modules import PolicySpec
            >>> PolicySpec.for_env("Pendulum-v1").obs_high  # Pendulum's finite bounds
            (1.0, 1.0, 8.0)
        """
        from torchrl.envs import EnvBase

        from torchrl_opc.envs import ENV_NAMES, check_env_name

        if isinstance(env, str):
            if check_env_name(env) in ENV_NAMES:
                module = importlib.import_module(f"torchrl_opc.envs.{env}")
                return cls(
                    obs_low=tuple(module.OBSERVATION_LOW),
                    obs_high=tuple(module.OBSERVATION_HIGH),
                    action_dim=module.ACTION_DIM,
                )
            return _spec_for_name(env)
        if not isinstance(env, EnvBase):
            raise TypeError(f"env must be an env name or a torchrl EnvBase, got {type(env)}.")
        return _spec_from_env(cls, env)

    @property
    def obs_dim(self) -> int:
        """Number of observation dimensions."""
        return len(self.obs_low)

    @property
    def layer_shapes(self) -> list[tuple[int, int]]:
        """``(out_features, in_features)`` of each linear layer, heads last (mean, log-std)."""
        sizes = (self.obs_dim, *self.hidden)
        hidden = [(out, inp) for inp, out in zip(sizes[:-1], sizes[1:], strict=True)]
        head = (self.action_dim, self.hidden[-1])
        return [*hidden, head, head]

    @property
    def num_params(self) -> int:
        """Length ``P`` of the flat parameter vector."""
        return sum(out * inp + out for out, inp in self.layer_shapes)

    def normalize(self, observation: torch.Tensor) -> torch.Tensor:
        """The fixed normalization layer: maps ``[obs_low, obs_high]`` to ``[-1, 1]``."""
        low = observation.new_tensor(self.obs_low)
        high = observation.new_tensor(self.obs_high)
        return (observation - (high + low) / 2) / ((high - low) / 2)

    def squash_log_std(self, raw: torch.Tensor) -> torch.Tensor:
        """Map the log-std head's output smoothly into ``[log_std_min, log_std_max]``."""
        span = self.log_std_max - self.log_std_min
        return self.log_std_min + span * (torch.tanh(raw) + 1) / 2


class PolicyMLP(nn.Module):
    """One policy of a :class:`PolicySpec` as a plain ``nn.Module``.

    Its ``parameters()`` flatten (``parameters_to_vector``) to the layout that
    :class:`PolicyPopulation` uses; it is the straightforward reference the
    batched evaluation is tested against.

    Args:
        spec: the architecture.

    Examples:
        >>> import torch
        >>> from torchrl_opc.modules import PolicyMLP, PolicySpec
        >>> mlp = PolicyMLP(PolicySpec.for_env("mountain_car"))
        >>> mean, log_std = mlp(torch.zeros(5, 2))
        >>> mean.shape, log_std.shape
        (torch.Size([5, 1]), torch.Size([5, 1]))
    """

    def __init__(self, spec: PolicySpec) -> None:
        super().__init__()
        self.policy_spec = spec
        *hidden, head, _ = spec.layer_shapes
        self.hidden = nn.ModuleList(nn.Linear(inp, out) for out, inp in hidden)
        self.mean_head = nn.Linear(head[1], head[0])
        self.log_std_head = nn.Linear(head[1], head[0])

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return the action mean (``tanh``-squashed) and the bounded log-std."""
        x = self.policy_spec.normalize(observation)
        for layer in self.hidden:
            x = nn.functional.elu(layer(x))
        return torch.tanh(self.mean_head(x)), self.policy_spec.squash_log_std(self.log_std_head(x))


def _batched_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``x [M, B, in] @ weight[M, out, in]^T + bias [M, 1, out]`` for every policy at once.

    One batched BLAS product: the fast path for many states per policy
    (likelihoods, action sets). Which kernel BLAS picks, and so the last bits of
    a row, may depend on the batch's size and layout; acting uses
    :func:`_rowwise_linear`. The bias is added in place to the fresh product (so
    is the ELU after it in :meth:`PolicyPopulation._features`); see
    ``benchmarks/README.md`` for the timings.
    """
    return torch.einsum("moi,mbi->mbo", weight, x).add_(bias)


# Elements of one product tensor of :func:`_rowwise_linear` (1 MiB of float32): larger
# batches are taken in chunks of policies, which keeps the products in cache.
ROWWISE_CHUNK = 2**18


def _rowwise_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """:func:`_batched_linear` whose every output row depends on that row's inputs only.

    The products are taken elementwise (each exactly rounded), then summed over
    the input features by one reduction over a fresh contiguous last dim,
    which reduces every row alike whatever the batch, its layout or the thread
    count. So a policy's action at a state is the same float whichever other
    policies and states are evaluated with it: what makes stores bit-identical
    whatever their chunks, slots or workers. As fast as BLAS for the few states
    per policy that acting evaluates (``benchmarks/README.md``).
    """
    rows = max(1, ROWWISE_CHUNK // max(1, math.prod(x.shape[1:-1]) * weight[0].numel()))
    if len(x) <= rows:
        return torch.mul(x.unsqueeze(-2), weight.unsqueeze(1)).sum(-1).add_(bias)
    return torch.cat(
        [
            _rowwise_linear(x[i : i + rows], weight[i : i + rows], bias[i : i + rows])
            for i in range(0, len(x), rows)
        ]
    )


def _rowwise_elu(x: torch.Tensor) -> torch.Tensor:
    """ELU (alpha 1) computed alike at every position of ``x``.

    ``nn.functional.elu`` takes a vectorized ``expm1`` for most elements and
    the scalar one for a tensor's last few, which differ in the last bit; the
    ``expm1`` kernel used here is vectorized throughout.
    """
    return torch.where(x > 0, x, torch.expm1(x))


class PolicyPopulation(TensorDictModuleBase):
    """``M`` policies of one :class:`PolicySpec`, held as one ``[M, P]`` tensor.

    All policies are evaluated in one batched matrix product per layer. As a
    TorchRL policy it reads ``"observation"`` and writes ``"action"`` (the
    deterministic mean by default, as the paper rolls out). Which policy acts on
    which entry: the input's ``"policy_id"`` (one index per entry) if it holds
    one; otherwise the flattened batch is laid out policy-major, ``M`` blocks of
    equal size (env slot ``j`` is acted on by policy ``j // (N // M)``). With
    ``M == 1`` any batch shape works, so a single policy runs in ``env.rollout``
    and TorchRL's ``Collector``.

    Args:
        spec: the architecture.
        params: ``[M, P]`` flat parameter vectors. Gradients flow through
            every output into ``params`` (it is stored as given, not copied, as
            a buffer: ``.to()`` moves it and ``state_dict()`` holds it).

    Keyword Args:
        deterministic: write the mean action (``True``, default) or a sample of
            the Gaussian policy, clipped to ``[-1, 1]``, drawn with ``generator``.
        generator: random generator for sampled actions.
        in_keys: the observation key (default ``["observation"]``).
        out_keys: the action key (default ``["action"]``).
        policy_id_key: the key of the per-slot policy index, if the input holds
            it (what :class:`~torchrl_opc.collectors.PolicyPopulationCollector` passes).

    Examples:
        >>> import torch
        >>> from torchrl_opc.envs import make_env
        >>> from torchrl_opc.modules import PolicyPopulation, PolicySpec
        >>> spec = PolicySpec.for_env("mountain_car")
        >>> pop = PolicyPopulation.uniform(spec, 4, generator=torch.Generator().manual_seed(0))
        >>> env = make_env("mountain_car", num_envs=8, seed=0)  # 2 slots per policy
        >>> env.rollout(3, pop)["action"].shape
        torch.Size([8, 3, 1])
        >>> from tensordict import TensorDict
        >>> td = TensorDict(observation=torch.zeros(3, 2), policy_id=torch.tensor([3, 0, 3]))
        >>> action = pop(td.auto_batch_size_())["action"]  # slots 0 and 2: policy 3
        >>> action.shape, bool((action[0] == action[2]).all())
        (torch.Size([3, 1]), True)
        >>> obs = torch.zeros(4, 10, 2)  # 10 states per policy
        >>> pop.log_prob(obs, torch.zeros(4, 10, 1)).shape
        torch.Size([4, 10])
    """

    def __init__(
        self,
        spec: PolicySpec,
        params: torch.Tensor,
        *,
        deterministic: bool = True,
        generator: torch.Generator | None = None,
        in_keys: Sequence[str | tuple[str, ...]] = ("observation",),
        out_keys: Sequence[str | tuple[str, ...]] = ("action",),
        policy_id_key: str | tuple[str, ...] = "policy_id",
    ) -> None:
        super().__init__()
        if not isinstance(params, torch.Tensor):
            raise TypeError(f"params must be a torch.Tensor, got {type(params).__name__}.")
        if not params.is_floating_point():  # an int matmul would give NaN-free garbage or fail
            raise TypeError(
                f"params must be a floating-point tensor (float32 or float64), got {params.dtype}."
            )
        if params.ndim != 2 or params.shape[-1] != spec.num_params or not len(params):
            raise ValueError(
                f"params must have shape [M >= 1, {spec.num_params}] for this spec, "
                f"got {list(params.shape)}."
            )
        self.policy_spec = spec
        # a buffer, held as given (gradients flow into it): .to() moves it, state_dict holds it
        self.register_buffer("params", params)
        self.deterministic = deterministic
        self.generator = generator
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys)
        self.policy_id_key = policy_id_key
        self._row_cache: tuple | None = None
        self._fixed_layers: list[tuple[torch.Tensor, torch.Tensor]] | None = None

    @classmethod
    def uniform(
        cls,
        spec: PolicySpec,
        num_policies: int,
        low: float = -2.5,
        high: float = 2.5,
        *,
        generator: torch.Generator | None = None,
        **kwargs,
    ) -> PolicyPopulation:
        """The paper's random initialization: every weight ~ ``U(low, high)`` (App. E).

        Args:
            spec: the architecture.
            num_policies: ``M``.
            low: lower bound of the uniform distribution.
            high: upper bound.
            generator: random generator (same seed, same population).
            **kwargs: forwarded to the constructor.
        """
        check_positive_int("num_policies", num_policies)
        check_memory_request(
            "num_policies", num_policies, 4 * num_policies * spec.num_params, "parameters"
        )
        if not high > low:
            raise ValueError(f"high must exceed low, got low={low}, high={high}.")
        params = torch.empty(num_policies, spec.num_params)
        params.uniform_(low, high, generator=generator)
        return cls(spec, params, **kwargs)

    def __len__(self) -> int:
        return self.params.shape[0]

    def __getitem__(self, index) -> PolicyPopulation:
        """A sub-population (``index`` selects rows of :attr:`params`)."""
        params = self.params[index]
        return self._with_params(params.unsqueeze(0) if params.ndim == 1 else params)

    def to_module(self, index: int) -> PolicyMLP:
        """Policy ``index`` as a standalone :class:`PolicyMLP` (a copy of its parameters)."""
        module = PolicyMLP(self.policy_spec)
        nn.utils.vector_to_parameters(self.params[index].detach().clone(), module.parameters())
        return module

    def _layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Views ``(weight [M, out, in], bias [M, 1, out])`` into :attr:`params`.

        (Contiguous copies for the per-slot populations :meth:`_rows` keeps.)
        """
        if self._fixed_layers is not None:
            return self._fixed_layers
        layers, offset = [], 0
        for out, inp in self.policy_spec.layer_shapes:
            weight = self.params[:, offset : offset + out * inp].view(-1, out, inp)
            offset += out * inp
            bias = self.params[:, offset : offset + out].view(-1, 1, out)
            offset += out
            layers.append((weight, bias))
        return layers

    def _features(self, observation: torch.Tensor, *, rowwise: bool = False) -> torch.Tensor:
        """Last hidden layer ``[M, B, hidden[-1]]`` of every policy.

        ``rowwise=True`` computes every row alike whatever the batch
        (:func:`_rowwise_linear`, :func:`_rowwise_elu`): the acting path.
        """
        if observation.ndim not in (2, 3) or observation.shape[-1] != self.policy_spec.obs_dim:
            raise ValueError(
                f"observation must have shape [M, B, {self.policy_spec.obs_dim}] or "
                f"[B, {self.policy_spec.obs_dim}], got {list(observation.shape)}."
            )
        if observation.ndim == 3 and observation.shape[0] != len(self):
            raise ValueError(
                f"observation's leading dim must equal the {len(self)} policies, "
                f"got {list(observation.shape)}."
            )
        x = self.policy_spec.normalize(observation.to(self.params.dtype))
        if x.ndim == 2:
            x = x.expand(len(self), *x.shape)
        for weight, bias in self._layers()[:-2]:
            if rowwise:
                x = _rowwise_elu(_rowwise_linear(x, weight, bias))
            else:
                x = nn.functional.elu(_batched_linear(x, weight, bias), inplace=True)
        return x

    def distribution_params(
        self, observation: torch.Tensor, *, rowwise: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-std of every policy's action distribution.

        Args:
            observation: ``[M, B, obs_dim]`` (policy ``i`` acts on row ``i``) or
                ``[B, obs_dim]`` (every policy acts on the same states).
            rowwise: compute every row alike whatever the batch (bit-identical
                whichever policies and states are evaluated together; what
                acting uses) instead of by batched BLAS products (faster for
                many states per policy; the last bits may depend on the batch).

        Returns:
            ``mean`` and ``log_std``, each ``[M, B, action_dim]``.
        """
        x = self._features(observation, rowwise=rowwise)
        linear = _rowwise_linear if rowwise else _batched_linear
        (w_mean, b_mean), (w_std, b_std) = self._layers()[-2:]
        mean = torch.tanh(linear(x, w_mean, b_mean))
        log_std = self.policy_spec.squash_log_std(linear(x, w_std, b_std))
        return mean, log_std

    def mean_action(self, observation: torch.Tensor, *, rowwise: bool = False) -> torch.Tensor:
        """Deterministic actions ``[M, B, action_dim]`` (as in :meth:`distribution_params`)."""
        weight, bias = self._layers()[-2]
        linear = _rowwise_linear if rowwise else _batched_linear
        return torch.tanh(linear(self._features(observation, rowwise=rowwise), weight, bias))

    def distribution(self, observation: torch.Tensor) -> Independent:
        """Every policy's Gaussian action distribution, batch ``[M, B]``."""
        mean, log_std = self.distribution_params(observation)
        return Independent(Normal(mean, log_std.exp()), 1)

    def log_prob(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Differentiable ``log pi_i(a | s)`` of every policy, ``[M, B]``.

        Args:
            observation: ``[M, B, obs_dim]`` or ``[B, obs_dim]``.
            action: ``[M, B, action_dim]`` or ``[B, action_dim]`` (broadcast).
        """
        if action.shape[-1] != self.policy_spec.action_dim:
            raise ValueError(
                f"action's last dim must be {self.policy_spec.action_dim}, "
                f"got {list(action.shape)}."
            )
        return self.distribution(observation).log_prob(action.to(self.params.dtype))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Act on ``tensordict[in_keys[0]]``, writing ``out_keys[0]``.

        If ``tensordict`` holds :attr:`policy_id_key`, entry ``j`` is acted on
        by policy ``policy_id[j]`` (any layout: what the population collector
        passes, one policy per env slot); otherwise the batch is split
        policy-major into ``M`` equal blocks.
        """
        observation = tensordict.get(self.in_keys[0])
        batch = observation.shape[:-1]
        num_slots = math.prod(batch)
        policy_id = tensordict.get(self.policy_id_key, None)
        if policy_id is not None:
            policies = self._rows(policy_id.reshape(-1), num_slots)
            obs = observation.reshape(num_slots, 1, -1)
        elif num_slots % len(self):
            raise ValueError(
                f"the observation batch {list(batch)} ({num_slots} slots) cannot be split "
                f"evenly among {len(self)} policies (or give each slot a {self.policy_id_key!r})."
            )
        else:
            policies = self
            obs = observation.reshape(len(self), num_slots // len(self), -1)
        if self.deterministic:
            action = policies.mean_action(obs, rowwise=True)
        else:
            mean, log_std = policies.distribution_params(obs, rowwise=True)
            noise = torch.randn(
                mean.shape, generator=self.generator, dtype=mean.dtype, device=mean.device
            )
            action = (mean + log_std.exp() * noise).clamp(-1, 1)
        tensordict.set(self.out_keys[0], action.reshape(*batch, -1).to(observation.dtype))
        return tensordict

    def _rows(self, policy_id: torch.Tensor, num_slots: int) -> PolicyPopulation:
        """The policies ``policy_id`` (one per slot) as a population of ``num_slots``.

        Without gradients, the gathered parameters are kept and only the rows
        whose id changed since the last call are gathered again (a collector's
        slots change policy only when an episode ends); any in-place change of
        :attr:`params` invalidates the cache.
        """
        if policy_id.dtype.is_floating_point or policy_id.dtype == torch.bool:
            raise TypeError(f"{self.policy_id_key!r} must be integer, got {policy_id.dtype}.")
        if policy_id.numel() != num_slots:
            raise ValueError(
                f"{self.policy_id_key!r} must hold one id per slot ({num_slots}), "
                f"got {policy_id.numel()}."
            )
        policy_id = policy_id.to(torch.int64)
        if num_slots and not 0 <= int(policy_id.min()) <= int(policy_id.max()) < len(self):
            raise ValueError(
                f"{self.policy_id_key!r} must be in [0, {len(self)}) (this population's "
                f"policies), got ids in [{int(policy_id.min())}, {int(policy_id.max())}]."
            )
        if torch.is_grad_enabled() and self.params.requires_grad:
            return self[policy_id]
        version = (self.params.data_ptr(), self.params._version)
        cached = self._row_cache
        if cached is None or cached[0] != version or cached[1].shape != policy_id.shape:
            slots = self._with_params(self.params[policy_id])
            # each layer's weights laid out contiguously: acting runs ~1.3x faster (same floats)
            slots._fixed_layers = [(w.contiguous(), b.contiguous()) for w, b in slots._layers()]
        else:
            slots, changed = cached[2], (cached[1] != policy_id).nonzero().squeeze(-1)
            if len(changed):
                new = policy_id[changed]
                slots.params[changed] = self.params[new]
                for (weight, bias), (w, b) in zip(slots._fixed_layers, self._layers(), strict=True):
                    weight[changed], bias[changed] = w[new], b[new]
        self._row_cache = (version, policy_id.clone(), slots)
        return slots

    def _with_params(self, params: torch.Tensor) -> PolicyPopulation:
        """This population's settings over other parameters."""
        return type(self)(
            self.policy_spec,
            params,
            deterministic=self.deterministic,
            generator=self.generator,
            in_keys=self.in_keys,
            out_keys=self.out_keys,
            policy_id_key=self.policy_id_key,
        )


@functools.cache
def _spec_for_name(name: str) -> PolicySpec:
    """The spec of a non-paper env name, computed once per process (a seeded pilot)."""
    from torchrl_opc.envs import make_env

    env = make_env(name, num_envs=PILOT_SLOTS, seed=PILOT_SEED)
    try:
        return _spec_from_env(PolicySpec, env)
    finally:
        env.close()


def _spec_from_env(cls: type[PolicySpec], env: EnvBase) -> PolicySpec:
    """A spec from an env's specs, the non-finite observation bounds from :func:`pilot_bounds`."""
    from torchrl.data import Bounded

    from torchrl_opc.envs.serial_fallback import check_continuous_specs

    name = getattr(env, "ENV_NAME", type(env).__name__)
    low, high = check_continuous_specs(name, env)
    if not (bool((low == -1).all()) and bool((high == 1).all())):
        raise ValueError(
            f"env {name!r} has action bounds [{low.tolist()}, {high.tolist()}]; the policies "
            "act in [-1, 1] (tanh): build the env with torchrl_opc.envs.make_env (or "
            "register_env), which maps its bounds onto [-1, 1]."
        )
    spec = env.observation_spec["observation"]
    obs_dim = spec.shape[-1]
    obs_low = torch.full((obs_dim,), -math.inf, dtype=torch.float64)
    obs_high = torch.full((obs_dim,), math.inf, dtype=torch.float64)
    if isinstance(spec, Bounded):
        obs_low = spec.space.low.reshape(-1, obs_dim)[0].to(torch.float64)
        obs_high = spec.space.high.reshape(-1, obs_dim)[0].to(torch.float64)
    finite = torch.isfinite(obs_low) & torch.isfinite(obs_high)
    if not finite.all():
        pilot_low, pilot_high = pilot_bounds(env, action_dim=low.numel())
        obs_low = torch.where(finite, obs_low, pilot_low)
        obs_high = torch.where(finite, obs_high, pilot_high)
    return cls(
        obs_low=tuple(obs_low.tolist()), obs_high=tuple(obs_high.tolist()), action_dim=low.numel()
    )


def pilot_bounds(
    env: EnvBase, *, action_dim: int, seed: int = PILOT_SEED
) -> tuple[torch.Tensor, torch.Tensor]:
    """Observation bounds of an env from a pilot rollout of random behaviors.

    A quarter of the env's slots (at least one) act uniformly at random in
    ``[-1, 1]``; the others follow random policies of the paper's
    initialization (:meth:`PolicyPopulation.uniform`) normalized with the
    bounds of a first pass of random actions. Every slot runs one episode, up
    to 500 steps (or the env's ``max_steps``). The bounds are the 1% and 99% quantiles of
    all states visited, per dimension, widened where they (nearly) coincide
    and rounded outwards to two significant digits of their range, so that
    tiny numerical differences between machines do not move them.

    Args:
        env: a TorchRL env (batched or not) with a flat ``"observation"``.
        action_dim: the action's dimension.
        seed: seeds the env, the random actions and the random policies.

    Returns:
        ``(low, high)``, float64 ``[obs_dim]``.

    Examples:
        >>> from torchrl_opc.envs import make_env
        >>> from torchrl_opc.modules.policy import pilot_bounds
        >>> env = make_env("hopper", num_envs=8, seed=0)
        >>> low, high = pilot_bounds(env, action_dim=3)
        >>> bool(low[0] < 1.25 < high[0])  # the torso's height starts at 1.25
        True
    """
    generator = torch.Generator().manual_seed(seed)
    steps = min(PILOT_STEPS, getattr(env, "max_steps", PILOT_STEPS))

    def uniform(td: TensorDictBase) -> torch.Tensor:
        shape = (*td.batch_size, action_dim)
        return torch.rand(shape, generator=generator) * 2 - 1

    first = _pilot_states(env, uniform, steps, seed)
    low, high = _robust_range(first)
    provisional = PolicySpec(tuple(low.tolist()), tuple(high.tolist()), action_dim)
    num_slots = max(1, math.prod(env.batch_size))
    population = PolicyPopulation.uniform(provisional, num_slots, generator=generator)
    num_random = max(1, num_slots // 4)

    def mixed(td: TensorDictBase) -> torch.Tensor:
        obs = td["observation"].reshape(num_slots, 1, -1)
        with torch.no_grad():
            action = population.mean_action(obs).reshape(num_slots, action_dim)
        action[:num_random] = torch.rand(num_random, action_dim, generator=generator) * 2 - 1
        return action.reshape(*td.batch_size, action_dim)

    return _robust_range(torch.cat([first, _pilot_states(env, mixed, steps, seed + 1)]))


def _pilot_states(env: EnvBase, act, steps: int, seed: int) -> torch.Tensor:
    """The states ``[n, obs_dim]`` (float64) of one episode per slot of ``env`` under ``act``."""
    env.set_seed(seed)
    td = env.reset()
    states = []
    for _ in range(steps):
        live = ~td["done"].reshape(-1)
        states.append(td["observation"].reshape(live.numel(), -1)[live].to(torch.float64))
        td.set(env.action_key, act(td).to(env.action_spec.dtype))
        td = step_mdp(env.step(td), keep_other=False)
        if td["done"].all():
            break
    return torch.cat(states)


def _robust_range(states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Quantile bounds of ``states`` per dimension, widened if degenerate, rounded outwards."""
    quantiles = torch.tensor(PILOT_QUANTILES, dtype=states.dtype)
    low, high = torch.quantile(states, quantiles, dim=0)
    pad = torch.clamp(1e-2 * torch.maximum(low.abs(), high.abs()), min=1e-3)
    narrow = high - low < pad
    low, high = torch.where(narrow, low - pad, low), torch.where(narrow, high + pad, high)
    step = 10.0 ** (torch.floor(torch.log10(high - low)) - 1)
    return torch.floor(low / step) * step, torch.ceil(high / step) * step
