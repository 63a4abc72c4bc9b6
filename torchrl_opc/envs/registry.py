"""Which envs the package knows, by name, and their tasks (App. E, and a user's own).

An env name is one of the paper's three (``"mountain_car"``, ``"reacher"``,
``"hopper"``), any registered Gymnasium id (a MuJoCo env is batched natively by
:class:`~torchrl_opc.envs.gymnasium_mujoco.GymnasiumMujocoEnv`, any other
continuous-action env by
:class:`~torchrl_opc.envs.serial_fallback.SerialFallbackEnv`), or a name given
to a factory of one's own TorchRL env with :func:`register_env`. An id is
looked at the first time it is named, in this process.

A task is a function of one transition TensorDict of any batch shape ``B``
holding ``"observation"``, ``"action"``, ``("next", "observation")``,
``("next", "terminated")`` and the env's extra ``"next"`` entries (its
``EXTRA_KEYS``: Hopper's ``"x_velocity"``; a Gymnasium env's own reward
``"env_reward"`` and its scalar step ``info`` entries), returning float32
``B + (1,)``. The envs call the same functions inside ``_step``, so a
reward-free collection can be scored on every task afterwards with
:func:`task_reward`, and the scores equal what the env would have paid. Every
env but the paper's has the task ``"standard"``, its own reward; add tasks with
:func:`register_task`.

Registrations live in the process that makes them: a worker process (Ray, a
spawned collector) knows a user's env or task only if it registers them too
(an import of the user's module that registers them does).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence

import gymnasium
import torch
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

import torchrl_opc.envs.hopper as hopper
import torchrl_opc.envs.mountain_car as mountain_car
import torchrl_opc.envs.reacher as reacher
from torchrl_opc._checks import check_positive_int
from torchrl_opc.envs.gymnasium_mujoco import (
    check_gymnasium_spaces,
    gymnasium_mujoco_class,
    standard_reward,
)
from torchrl_opc.envs.mujoco_batch import gymnasium_asset_warnings_silenced
from torchrl_opc.envs.serial_fallback import EnvFactory, fallback_class, gymnasium_factory

__all__ = [
    "ENV_CLASSES",
    "ENV_NAMES",
    "TASKS",
    "TASK_REWARDS",
    "check_env_name",
    "check_task",
    "register_env",
    "register_task",
    "task_reward",
]

RewardFn = Callable[[TensorDictBase], torch.Tensor]

#: The paper's envs.
ENV_NAMES: tuple[str, ...] = ("mountain_car", "reacher", "hopper")

_CLASSES: dict[str, type[EnvBase]] = {
    "mountain_car": mountain_car.MountainCarEnv,
    "reacher": reacher.ReacherEnv,
    "hopper": hopper.HopperEnv,
}
# Each env's tasks: the dict its class reads, so a registered task is the env's too.
_REWARDS: dict[str, dict[str, RewardFn]] = {
    "mountain_car": mountain_car.TASK_REWARDS,
    "reacher": reacher.TASK_REWARDS,
    "hopper": hopper.TASK_REWARDS,
}
# The extra "next" keys each task reads, as declared (the paper's tasks: not declared).
_TASK_KEYS: dict[str, dict[str, tuple[str, ...]]] = {name: {} for name in ENV_NAMES}


def _resolve(name: str) -> type[EnvBase]:
    """The env class of ``name``, building it on first use of a Gymnasium id."""
    if not isinstance(name, str):
        raise TypeError(f"env name must be a str, got {type(name).__name__}.")
    if name in _CLASSES:
        return _CLASSES[name]
    try:
        gymnasium.spec(name)
    except gymnasium.error.Error as err:
        raise ValueError(
            f"Unknown env name {name!r}: expected one of {list(ENV_NAMES)}, a registered "
            f"Gymnasium id (such as 'HalfCheetah-v5') or a name given to register_env "
            f"({err})."
        ) from None
    rewards: dict[str, RewardFn] = {"standard": standard_reward}
    with gymnasium_asset_warnings_silenced():
        probe = gymnasium.make(name, disable_env_checker=True)
    try:
        check_gymnasium_spaces(name, probe)
        native = isinstance(probe.unwrapped, MujocoEnv)
        max_steps = probe.spec.max_episode_steps
    finally:
        probe.close()
    if native:
        cls = gymnasium_mujoco_class(name, rewards)
    else:
        if max_steps is None:
            raise ValueError(
                f"env {name!r} is registered without max_episode_steps; register it with one."
            )
        cls = fallback_class(name, gymnasium_factory(name), max_steps, rewards)
    _add(name, cls, rewards)
    return cls


def _add(name: str, cls: type[EnvBase], rewards: dict[str, RewardFn]) -> None:
    _CLASSES[name], _REWARDS[name], _TASK_KEYS[name] = cls, rewards, {"standard": ()}


def register_env(name: str, factory: EnvFactory, *, max_steps: int) -> type[EnvBase]:
    """Give a factory of one's own unbatched TorchRL env a name the package accepts.

    The env is batched slot by slot by
    :class:`~torchrl_opc.envs.serial_fallback.SerialFallbackEnv`; its task
    ``"standard"`` is its own reward.

    Args:
        name: the new name (not a known env, nor a Gymnasium id).
        factory: returns a new unbatched env with a flat float ``"observation"``
            and a bounded continuous action; called once per slot.
        max_steps: the episodes' length limit.

    Returns:
        The env class (``make_env(name, ...)`` builds it).

    Raises:
        ValueError: if ``name`` is taken, or the env's specs are not supported.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> from torchrl_opc.envs import make_env, register_env
        >>> _ = register_env("my_pendulum", lambda: GymEnv("Pendulum-v1"), max_steps=50)
        >>> make_env("my_pendulum", "standard", num_envs=2, seed=0).rollout(60).shape
        torch.Size([2, 50])
    """
    if not isinstance(name, str) or not name:
        raise TypeError(f"name must be a non-empty str, got {name!r}.")
    if not callable(factory):
        raise TypeError(f"factory must be callable, got {type(factory).__name__}.")
    check_positive_int("max_steps", max_steps)
    if name in _CLASSES or name in gymnasium.registry:
        raise ValueError(f"env name {name!r} is taken; choose another.")
    rewards: dict[str, RewardFn] = {"standard": standard_reward}
    cls = fallback_class(name, factory, max_steps, rewards)
    _add(name, cls, rewards)
    return cls


def check_env_name(name: str) -> str:
    """Return ``name`` if it names a supported env, else raise saying why not.

    Raises:
        ValueError: for an unknown name (listing what is accepted) or an env
            whose observations or episodes are not supported.
        TypeError: for a non-str name, or an env with unsupported spaces
            (discrete actions, ...).
    """
    _resolve(name)
    return name


def check_task(name: str, task: str | None) -> str | None:
    """Return ``task`` if it is ``None`` or a task of env ``name``, else raise ``ValueError``."""
    check_env_name(name)
    if task is not None and task not in _REWARDS[name]:
        raise ValueError(
            f"Unknown task {task!r} for env {name!r}: expected None (reward-free) "
            f"or one of {list(_REWARDS[name])}."
        )
    return task


def register_task(env: str | EnvBase, name: str, fn: RewardFn, *, keys: Sequence[str] = ()) -> None:
    """Add a task of one's own to an env: ``make_env(env, name)`` then pays ``fn``.

    Args:
        env: the env's name, or an env built by ``make_env``.
        name: the task's name (new for that env).
        fn: the reward of one transition TensorDict of any batch shape ``B``
            (see the module docstring), returning float32 ``B + (1,)``; it must
            not modify its input.
        keys: the extra ``"next"`` entries ``fn`` reads beyond the observation,
            action and ``terminated`` (e.g. ``("x_velocity",)``): each must be
            one of the env's ``EXTRA_KEYS``, which the env stores every step.

    Raises:
        ValueError: if the task exists, or a key is not one the env stores.
        TypeError: if ``fn`` is not callable.

    Examples:
        >>> from torchrl_opc.envs import TASKS, make_env, register_task, task_reward
        >>> register_task("Walker2d-v5", "doc_backward",
        ...               lambda td: -td["next", "x_velocity"], keys=["x_velocity"])
        >>> "doc_backward" in TASKS["Walker2d-v5"]
        True
        >>> env = make_env("Walker2d-v5", num_envs=2, seed=0, num_threads=1)
        >>> task_reward("Walker2d-v5", "doc_backward", env.rollout(3)).shape
        torch.Size([2, 3, 1])
    """
    env_name = env if isinstance(env, str) else getattr(env, "ENV_NAME", None)
    if env_name is None:
        raise TypeError(
            f"env must be an env name or an env built by make_env, got {type(env).__name__}."
        )
    cls = _resolve(env_name)
    if not isinstance(name, str) or not name:
        raise TypeError(f"task name must be a non-empty str, got {name!r}.")
    if not callable(fn):
        raise TypeError(f"fn must be callable, got {type(fn).__name__}.")
    if name in _REWARDS[env_name]:
        raise ValueError(f"env {env_name!r} already has a task {name!r}; choose another name.")
    keys = tuple(keys)
    available = tuple(getattr(cls, "EXTRA_KEYS", ()))
    missing = [key for key in keys if key not in available]
    if missing:
        raise ValueError(
            f"task {name!r} declares keys {missing} that env {env_name!r} does not store; "
            f"it stores {list(available)} beyond the observation, action and terminated."
        )
    _REWARDS[env_name][name] = fn
    _TASK_KEYS[env_name][name] = keys


def task_reward(name: str, task: str, transitions: TensorDictBase) -> torch.Tensor:
    """Reward of ``task`` on env ``name`` for every transition in ``transitions``.

    Args:
        name: env name.
        task: task name, one of ``TASKS[name]``.
        transitions: a TensorDict of any batch shape ``B`` holding the keys
            listed in this module's docstring (a stored trajectory
            ``[N, T]`` works as is).

    Returns:
        A float tensor of shape ``B + (1,)``. Padded (invalid) steps of a stored
        trajectory get a reward too: multiply by ``"mask"`` before summing.

    Raises:
        ValueError: for an unknown task, or ``transitions`` without a key the
            task declared.

    Examples:
        >>> from torchrl_opc.envs import make_env, task_reward
        >>> env = make_env("mountain_car", num_envs=4, seed=0)
        >>> rollout = env.rollout(10)
        >>> task_reward("mountain_car", "speed", rollout).shape
        torch.Size([4, 10, 1])
    """
    check_task(name, task)
    if task is None:
        raise ValueError(f"task must be one of {list(_REWARDS[name])}, got None.")
    for key in _TASK_KEYS[name].get(task, ()):
        if ("next", key) not in transitions.keys(include_nested=True):
            raise ValueError(
                f"task {task!r} of env {name!r} reads ('next', {key!r}), which the "
                "transitions do not hold (a store collected without it cannot be scored)."
            )
    return _REWARDS[name][task](transitions)


class _EnvClasses(Mapping[str, type[EnvBase]]):
    """``ENV_CLASSES[name]``: the env class of any supported name (resolved on first use)."""

    def __getitem__(self, name: str) -> type[EnvBase]:
        return _resolve(name)

    def __contains__(self, name: object) -> bool:
        try:
            _resolve(name)  # type: ignore[arg-type]
        except (ValueError, TypeError):
            return False
        return True

    def __iter__(self) -> Iterator[str]:
        return iter(list(_CLASSES))

    def __len__(self) -> int:
        return len(_CLASSES)


class _TaskNames(Mapping[str, tuple[str, ...]]):
    """``TASKS[name]``: the task names of any supported env."""

    def __getitem__(self, name: str) -> tuple[str, ...]:
        check_env_name(name)
        return tuple(_REWARDS[name])

    def __iter__(self) -> Iterator[str]:
        return iter(list(_REWARDS))

    def __len__(self) -> int:
        return len(_REWARDS)


class _TaskRewards(Mapping[str, Mapping[str, RewardFn]]):
    """``TASK_REWARDS[name][task]``: the reward function of a task (read-only view)."""

    def __getitem__(self, name: str) -> Mapping[str, RewardFn]:
        check_env_name(name)
        return dict(_REWARDS[name])

    def __iter__(self) -> Iterator[str]:
        return iter(list(_REWARDS))

    def __len__(self) -> int:
        return len(_REWARDS)


#: The env class of every supported name (``ENV_CLASSES[name].MAX_STEPS``).
ENV_CLASSES: Mapping[str, type[EnvBase]] = _EnvClasses()
#: The task names of every supported env.
TASKS: Mapping[str, tuple[str, ...]] = _TaskNames()
#: The reward function of every task.
TASK_REWARDS: Mapping[str, Mapping[str, RewardFn]] = _TaskRewards()
