"""The paper's environments (App. E) as batched TorchRL envs, and their tasks."""

from __future__ import annotations

from torchrl.envs import EnvBase

from torchrl_opc._checks import check_positive_int
from torchrl_opc.envs.hopper import HopperEnv
from torchrl_opc.envs.mountain_car import MountainCarEnv
from torchrl_opc.envs.reacher import ReacherEnv
from torchrl_opc.envs.tasks import ENV_NAMES, TASKS, check_env_name, check_task, task_reward

ENV_CLASSES: dict[str, type[EnvBase]] = {
    "mountain_car": MountainCarEnv,
    "reacher": ReacherEnv,
    "hopper": HopperEnv,
}


def make_env(
    name: str,
    task: str | None = None,
    *,
    num_envs: int = 1,
    seed: int | None = None,
    num_threads: int | None = None,
) -> EnvBase:
    """Build one of the paper's envs with ``batch_size=[num_envs]``.

    Args:
        name: ``"mountain_car"``, ``"reacher"`` or ``"hopper"``.
        task: a task of that env (see :data:`TASKS`), or ``None`` for the
            reward-free env of the pre-training stage (reward always 0).
        num_envs: number of env slots stepped together.
        seed: seed of the env's initial-state generator.
        num_threads: native threads stepping a MuJoCo env's simulations (default:
            the CPUs available to the process); mountain_car steps in torch and
            ignores it.

    Returns:
        A TorchRL env that passes :func:`torchrl.envs.utils.check_env_specs`;
        episodes are truncated at the env's ``max_steps``.

    Examples:
        >>> from torchrl_opc.envs import make_env
        >>> env = make_env("hopper", "forward", num_envs=8, seed=0)
        >>> env.rollout(5)["next", "reward"].shape
        torch.Size([8, 5, 1])
    """
    check_task(name, task)
    check_positive_int("num_envs", num_envs)
    if num_threads is not None:
        check_positive_int("num_threads", num_threads)
    if name == "mountain_car":
        env = ENV_CLASSES[name](task, num_envs=num_envs)
    else:
        env = ENV_CLASSES[name](task, num_envs=num_envs, num_threads=num_threads)
    if seed is not None:
        env.set_seed(seed)
    return env


__all__ = [
    "ENV_CLASSES",
    "ENV_NAMES",
    "TASKS",
    "HopperEnv",
    "MountainCarEnv",
    "ReacherEnv",
    "check_env_name",
    "check_task",
    "make_env",
    "task_reward",
]
