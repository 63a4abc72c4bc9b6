"""Batched TorchRL envs and their tasks: the paper's three (App. E) and one's own.

``make_env`` takes the paper's names, any registered Gymnasium id (MuJoCo envs
batched natively, others slot by slot) or a name given with ``register_env``;
``register_task`` adds tasks. ``docs/ENV_CONTRACT.md`` says what every env
provides.
"""

from __future__ import annotations

from torchrl.envs import EnvBase

from torchrl_opc._checks import check_memory_request, check_positive_int
from torchrl_opc.envs.gymnasium_mujoco import GymnasiumMujocoEnv
from torchrl_opc.envs.hopper import HopperEnv
from torchrl_opc.envs.mountain_car import MountainCarEnv
from torchrl_opc.envs.reacher import ReacherEnv
from torchrl_opc.envs.registry import (
    ENV_CLASSES,
    ENV_NAMES,
    TASK_REWARDS,
    TASKS,
    check_env_name,
    check_task,
    register_env,
    register_task,
    task_reward,
)
from torchrl_opc.envs.serial_fallback import SerialFallbackEnv


def make_env(
    name: str,
    task: str | None = None,
    *,
    num_envs: int = 1,
    seed: int | None = None,
    num_threads: int | None = None,
) -> EnvBase:
    """Build env ``name`` with ``batch_size=[num_envs]``.

    Args:
        name: ``"mountain_car"``, ``"reacher"``, ``"hopper"``, a registered
            Gymnasium id (``"HalfCheetah-v5"``; any continuous-action env) or a
            name given with :func:`register_env`.
        task: a task of that env (see :data:`TASKS`), or ``None`` for the
            reward-free env of the pre-training stage (reward always 0).
        num_envs: number of env slots stepped together.
        seed: seed of the env's initial-state generator.
        num_threads: native threads stepping a MuJoCo env's simulations (default:
            the CPUs available to the process); mountain_car (stepped in torch)
            and the fallback envs (stepped slot by slot) ignore it.

    Returns:
        A TorchRL env that passes :func:`torchrl.envs.utils.check_env_specs`;
        episodes are truncated at the env's ``max_steps``.

    Raises:
        ValueError: for an unknown env or task, or an env that is not
            supported (saying why).
        TypeError: for an env with discrete actions or non-vector observations.

    Examples:
        >>> from torchrl_opc.envs import make_env
        >>> env = make_env("hopper", "forward", num_envs=8, seed=0)
        >>> env.rollout(5)["next", "reward"].shape
        torch.Size([8, 5, 1])
        >>> walker = make_env("Walker2d-v5", "standard", num_envs=2, seed=0)
        >>> walker.rollout(3)["next", "x_velocity"].shape
        torch.Size([2, 3, 1])
    """
    check_task(name, task)
    check_positive_int("num_envs", num_envs)
    check_memory_request("num_envs", num_envs, _BYTES_PER_SLOT * num_envs, "env slots")
    if num_threads is not None:
        check_positive_int("num_threads", num_threads)
    if ENV_CLASSES[name] is MountainCarEnv:
        env = MountainCarEnv(task, num_envs=num_envs)
    else:
        env = ENV_CLASSES[name](task, num_envs=num_envs, num_threads=num_threads)
    if seed is not None:
        env.set_seed(seed)
    return env


_BYTES_PER_SLOT = 64
"""A lower bound of an env slot's memory (its observation, action and flags)."""

__all__ = [
    "ENV_CLASSES",
    "ENV_NAMES",
    "TASKS",
    "TASK_REWARDS",
    "GymnasiumMujocoEnv",
    "HopperEnv",
    "MountainCarEnv",
    "ReacherEnv",
    "SerialFallbackEnv",
    "check_env_name",
    "check_task",
    "make_env",
    "register_env",
    "register_task",
    "task_reward",
]
