"""The paper's downstream tasks (App. E) as reward functions of stored transitions.

Every task reward is a function of one transition TensorDict holding
``"observation"``, ``"action"``, ``("next", "observation")`` and the env's extra
``"next"`` entries (for example Hopper's ``("next", "x_velocity")`` and
``("next", "terminated")``). The batched envs call the same functions inside
``_step``, so a reward-free collection can be scored on every task afterwards
with :func:`task_reward`, and the scores equal what the env would have paid.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase

from torchrl_opc.envs import hopper, mountain_car, reacher

RewardFn = Callable[[TensorDictBase], torch.Tensor]

TASK_REWARDS: dict[str, dict[str, RewardFn]] = {
    "mountain_car": mountain_car.TASK_REWARDS,
    "reacher": reacher.TASK_REWARDS,
    "hopper": hopper.TASK_REWARDS,
}
ENV_NAMES: tuple[str, ...] = tuple(TASK_REWARDS)
TASKS: dict[str, tuple[str, ...]] = {name: tuple(fns) for name, fns in TASK_REWARDS.items()}


def check_env_name(name: str) -> str:
    """Return ``name`` if it is a known env, else raise a ``ValueError`` listing them."""
    if name not in TASK_REWARDS:
        raise ValueError(f"Unknown env name {name!r}: expected one of {list(ENV_NAMES)}.")
    return name


def check_task(name: str, task: str | None) -> str | None:
    """Return ``task`` if it is ``None`` or a task of env ``name``, else raise ``ValueError``."""
    check_env_name(name)
    if task is not None and task not in TASK_REWARDS[name]:
        raise ValueError(
            f"Unknown task {task!r} for env {name!r}: expected None (reward-free) "
            f"or one of {list(TASKS[name])}."
        )
    return task


def task_reward(name: str, task: str, transitions: TensorDictBase) -> torch.Tensor:
    """Reward of ``task`` on env ``name`` for every transition in ``transitions``.

    Args:
        name: env name, one of :data:`ENV_NAMES`.
        task: task name, one of ``TASKS[name]``.
        transitions: a TensorDict of any batch shape ``B`` holding the keys
            listed in this module's docstring (a stored trajectory
            ``[N, T]`` works as is).

    Returns:
        A float tensor of shape ``B + (1,)``. Padded (invalid) steps of a stored
        trajectory get a reward too: multiply by ``"mask"`` before summing.

    Examples:
        >>> from torchrl_opc.envs import make_env, task_reward
        >>> env = make_env("mountain_car", num_envs=4, seed=0)
        >>> rollout = env.rollout(10)
        >>> task_reward("mountain_car", "speed", rollout).shape
        torch.Size([4, 10, 1])
    """
    check_task(name, task)
    if task is None:
        raise ValueError(f"task must be one of {list(TASKS[name])}, got None.")
    return TASK_REWARDS[name][task](transitions)
