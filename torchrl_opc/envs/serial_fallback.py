"""Any other continuous-action env, batched by stepping one TorchRL env per slot.

:class:`SerialFallbackEnv` is the path for envs that are not Gymnasium MuJoCo
envs: a Gymnasium id (classic control such as ``"Pendulum-v1"``, through
TorchRL's :class:`~torchrl.envs.GymEnv`) or a factory of a user's own unbatched
TorchRL :class:`~torchrl.envs.EnvBase` (see ``torchrl_opc.envs.register_env``).
It gives them the contract of the paper's envs (``docs/ENV_CONTRACT.md``):
the same keys, actions in ``[-1, 1]``, done slots frozen until reset, partial
resets, per-slot seeds, the env's own reward stored as ``"env_reward"``.
Slower than the native envs: see ``benchmarks/bench_gymnasium_envs.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_opc._checks import check_positive_int
from torchrl_opc.envs._seeds import check_env_task, check_seeds
from torchrl_opc.envs.gymnasium_mujoco import ENV_REWARD_KEY

__all__ = ["SerialFallbackEnv", "check_continuous_specs", "fallback_class"]

RewardFn = Callable[[TensorDictBase], torch.Tensor]
EnvFactory = Callable[[], EnvBase]


def check_continuous_specs(name: str, env: EnvBase) -> tuple[torch.Tensor, torch.Tensor]:
    """The action bounds of a TorchRL env whose specs OPC's policies can act on.

    Supported: a flat float ``"observation"`` entry and a flat, continuous,
    bounded action.

    Args:
        name: the env's name, for the messages.
        env: the env (batched or not).

    Returns:
        The action's ``low`` and ``high``, float32 ``[act_dim]``.

    Raises:
        TypeError: for discrete actions.
        ValueError: for image (or any non-flat, or integer) observations, a
            missing ``"observation"`` and unbounded actions.
    """
    batch = len(env.batch_size)
    action = env.full_action_spec[env.action_key]
    if isinstance(action, Categorical) or not action.dtype.is_floating_point:
        raise TypeError(
            f"env {name!r} has a discrete {type(action).__name__} action spec; only continuous "
            "bounded actions are supported (OPC's policies are Gaussian over a bounded box)."
        )
    if not isinstance(action, Bounded) or len(action.shape) != batch + 1:
        raise ValueError(
            f"env {name!r} has a {type(action).__name__} action spec of shape "
            f"{list(action.shape)}; only flat actions with finite bounds (Bounded) are "
            "supported (the policies' tanh output is mapped onto them)."
        )
    low, high = action.space.low, action.space.high
    low = low.reshape(-1, low.shape[-1])[0].to(torch.float32)
    high = high.reshape(-1, high.shape[-1])[0].to(torch.float32)
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise ValueError(f"env {name!r} has unbounded actions; only finite bounds are supported.")
    if "observation" not in env.observation_spec.keys():
        raise ValueError(
            f"env {name!r} has no 'observation' entry (it has "
            f"{list(env.observation_spec.keys())}); a flat float 'observation' is required."
        )
    obs = env.observation_spec["observation"]
    if len(obs.shape) != batch + 1 or not obs.dtype.is_floating_point:
        raise ValueError(
            f"env {name!r} observes {obs.dtype} arrays of shape {list(obs.shape)}; only flat "
            "float state vectors are supported, not images."
        )
    return low, high


class SerialFallbackEnv(EnvBase):
    """``num_envs`` copies of an unbatched TorchRL env as one batched env (subclass per env).

    Build the class with :func:`fallback_class` (``make_env`` does). Each slot
    is its own env from ``FACTORY``; a step steps the live slots one after the
    other, in the calling thread (TorchRL's ``SerialEnv`` does the same, but
    steps every slot: here a done slot is frozen, same observation, reward 0,
    done, until it is reset). Actions in ``[-1, 1]`` are mapped affinely onto
    the env's action bounds. Episodes are truncated after ``MAX_STEPS`` steps
    (counted by the env) or when the slot's env truncates them itself.

    A slot's initial state comes from its env's ``set_seed(s)`` followed by
    ``reset()``, ``s`` drawn from this env's generator, so ``reset(td,
    seeds=...)`` (one int per reset slot) draws each slot as a 1-slot env
    seeded with it would. The env's own reward is the extra key
    ``"env_reward"`` (task ``"standard"``), 0 at a reset and for a frozen slot.

    Args:
        task: a task of the env (``"standard"`` or a registered one), or ``None``.
        num_envs: number of slots.
        device: torch device of the returned tensors (the slots' envs run on theirs).
        num_threads: ignored (the slots are stepped in the calling thread).

    Examples:
        >>> import torch
        >>> from torchrl_opc.envs.serial_fallback import fallback_class, gymnasium_factory
        >>> from torchrl_opc.envs.gymnasium_mujoco import standard_reward
        >>> cls = fallback_class("Pendulum-v1", gymnasium_factory("Pendulum-v1"), 200,
        ...                      {"standard": standard_reward})
        >>> env = cls("standard", num_envs=2)
        >>> _ = env.set_seed(0)
        >>> td = env.rollout(3)
        >>> td["next", "observation"].shape, bool((td["next", "reward"] < 0).all())
        (torch.Size([2, 3, 3]), True)
    """

    ENV_NAME: ClassVar[str]
    FACTORY: ClassVar[EnvFactory]
    MAX_STEPS: ClassVar[int]
    TASK_REWARDS: ClassVar[dict[str, RewardFn]]
    EXTRA_KEYS: ClassVar[tuple[str, ...]] = (ENV_REWARD_KEY,)
    batch_locked = True

    def __init__(
        self,
        task: str | None = None,
        *,
        num_envs: int = 1,
        device: torch.device | str = "cpu",
        num_threads: int | None = None,
    ) -> None:
        check_env_task(self.ENV_NAME, task, self.TASK_REWARDS)
        check_positive_int("num_envs", num_envs)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.task = task
        self.max_steps = self.MAX_STEPS
        self._reward_fn = self.TASK_REWARDS[task] if task is not None else None
        self._envs = [type(self).FACTORY() for _ in range(num_envs)]
        low, high = check_continuous_specs(self.ENV_NAME, self._envs[0])
        self._action_low, self._half_range = low, (high - low) / 2
        self._slot_obs_spec = self._envs[0].observation_spec["observation"]
        self.obs_dim = self._slot_obs_spec.shape[-1]
        self.action_dim = low.numel()
        self._obs = torch.zeros(num_envs, self.obs_dim)
        self._env_reward = torch.zeros(num_envs, 1)
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._terminated = torch.zeros(num_envs, 1, dtype=torch.bool)
        self._truncated = torch.zeros(num_envs, 1, dtype=torch.bool)
        self._generator = torch.Generator()
        self._set_seed(None)
        self._make_specs()

    def _make_specs(self) -> None:
        shape, dev = self.batch_size, self.device
        flag = Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=dev)
        scalar = Unbounded(shape=(*shape, 1), dtype=torch.float32, device=dev)
        obs_shape = (*shape, self.obs_dim)
        if isinstance(self._slot_obs_spec, Bounded):  # keep the env's bounds (Pendulum's)
            space = self._slot_obs_spec.space
            observation = Bounded(
                low=space.low.to(torch.float32).expand(obs_shape),
                high=space.high.to(torch.float32).expand(obs_shape),
                shape=obs_shape,
                dtype=torch.float32,
                device=dev,
            )
        else:
            observation = Unbounded(shape=obs_shape, dtype=torch.float32, device=dev)
        self.observation_spec = Composite(
            observation=observation,
            **{ENV_REWARD_KEY: scalar.clone()},
            shape=shape,
        )
        self.action_spec = Bounded(
            low=-1.0, high=1.0, shape=(*shape, self.action_dim), dtype=torch.float32, device=dev
        )
        self.reward_spec = scalar.clone()
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=shape
        )

    def _output(self) -> TensorDict:
        """Observation, env reward and done flags of every slot (fresh tensors)."""
        return TensorDict(
            {
                "observation": self._obs.clone(),
                ENV_REWARD_KEY: self._env_reward.clone(),
                "done": self._terminated | self._truncated,
                "terminated": self._terminated.clone(),
                "truncated": self._truncated.clone(),
            },
            batch_size=self.batch_size,
        ).to(self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        n = self.batch_size[0]
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        ids = np.arange(n) if reset is None else np.flatnonzero(reset.reshape(n).cpu().numpy())
        if kwargs.get("seeds") is not None:
            seeds = self._slot_seeds_from(check_seeds(kwargs["seeds"], ids.size))
        else:
            seeds = self._slot_seeds(ids.size)
        for i, seed in zip(ids.tolist(), seeds, strict=True):
            env = self._envs[i]
            env.set_seed(seed)
            self._obs[i] = env.reset()["observation"].to(torch.float32)
        self._env_reward[ids] = 0.0
        self._steps[ids] = 0
        self._terminated[ids] = False
        self._truncated[ids] = False
        return self._output()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"].detach().to("cpu", torch.float32)
        active = ~(self._terminated | self._truncated).reshape(-1)
        partial = tensordict.get("_step", None)
        if partial is not None:
            active &= partial.reshape(-1).cpu()
        self._env_reward[~active] = 0.0
        sel = active.nonzero().squeeze(-1)
        scaled = self._action_low + (action + 1) * self._half_range
        for i in sel.tolist():
            env = self._envs[i]
            out = env.step(TensorDict({env.action_key: scaled[i]}))["next"]
            self._obs[i] = out["observation"].to(torch.float32)
            self._env_reward[i] = out[env.reward_key].reshape(1).to(torch.float32)
            self._terminated[i] = bool(out["terminated"].any())
            self._truncated[i] = bool(out["truncated"].any())
        self._steps[sel.numpy()] += 1
        self._truncated[torch.from_numpy(self._steps >= self.MAX_STEPS)] = True
        out = self._output()
        reward = torch.zeros(self.batch_size[0], 1, device=self.device)
        if self._reward_fn is not None and sel.numel():
            transition = TensorDict(
                {
                    "observation": tensordict["observation"],
                    "action": tensordict["action"],
                    "next": out.select("observation", "terminated", *self.EXTRA_KEYS),
                },
                batch_size=self.batch_size,
                device=self.device,
            )
            index = sel.to(self.device)
            reward[index] = self._reward_fn(transition[index])
        out["reward"] = reward
        return out

    def _slot_seeds(self, n: int) -> list[int]:
        """``n`` seeds of the slots' envs, drawn from this env's generator."""
        return torch.randint(0, 2**62, (n,), generator=self._generator).tolist()

    def _slot_seeds_from(self, seeds: np.ndarray) -> list[int]:
        """One slot-env seed per seed, each drawn as ``_slot_seeds(1)`` from that seed.

        The env's own generator is left as it was.
        """
        saved = self._generator.get_state()
        try:
            out = []
            for seed in seeds.tolist():
                self._generator.manual_seed(seed)
                out.extend(self._slot_seeds(1))
        finally:
            self._generator.set_state(saved)
        return out

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close every slot's env, then this env."""
        for env in self._envs:
            env.close()
        super().close(raise_if_closed=raise_if_closed)


def gymnasium_factory(env_id: str) -> EnvFactory:
    """A factory of TorchRL's ``GymEnv(env_id)`` (Gymnasium's registration, wrappers included)."""
    from torchrl.envs import GymEnv

    def make() -> EnvBase:
        return GymEnv(env_id)

    return make


def fallback_class(
    name: str, factory: EnvFactory, max_steps: int, task_rewards: dict[str, RewardFn]
) -> type[SerialFallbackEnv]:
    """The :class:`SerialFallbackEnv` subclass of one env.

    Builds one env from ``factory`` to check its specs (:func:`check_continuous_specs`).

    Args:
        name: the env's name (its ``ENV_NAME``).
        factory: returns a new unbatched TorchRL env, with a flat float
            ``"observation"`` and a bounded continuous action.
        max_steps: the episodes' length limit.
        task_rewards: the env's tasks by name; the class keeps this dict.
    """
    check_positive_int("max_steps", max_steps)
    probe = factory()
    try:
        if not isinstance(probe, EnvBase):
            raise TypeError(
                f"the factory of env {name!r} must return a torchrl EnvBase, "
                f"got {type(probe).__name__}."
            )
        if probe.batch_size != torch.Size([]):
            raise ValueError(
                f"the factory of env {name!r} must return an unbatched env (batch_size []), "
                f"got batch_size {list(probe.batch_size)}."
            )
        check_continuous_specs(name, probe)
    finally:
        probe.close()
    attrs = {
        "ENV_NAME": name,
        "FACTORY": staticmethod(factory),
        "MAX_STEPS": int(max_steps),
        "TASK_REWARDS": task_rewards,
        "__module__": __name__,
        "__doc__": f"{name!r}, batched slot by slot (see :class:`SerialFallbackEnv`).",
    }
    cls_name = "".join(ch for ch in name.title() if ch.isalnum()) + "FallbackEnv"
    return type(cls_name, (SerialFallbackEnv,), attrs)
