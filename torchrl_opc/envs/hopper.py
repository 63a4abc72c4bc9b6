"""Hopper (App. E): gymnasium's ``Hopper-v5`` as a batched TorchRL env, and its tasks.

The physics, initial states, observation and termination are gymnasium's
``Hopper-v5`` with its default settings (see :class:`HopperEnv`). Tasks
(App. E, "Hopper") are functions of one stored transition, see
:data:`TASK_REWARDS`; they read the extra per-step key ``("next",
"x_velocity")``, the forward velocity exactly as gymnasium computes it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_opc.envs.mujoco_batch import BatchedMujocoEnv

__all__ = ["HopperEnv", "TASK_REWARDS", "is_healthy"]

MAX_STEPS: int = 1000
FRAME_SKIP: int = 4
ACTION_DIM: int = 3
# Paper's bounds: torso height and angle, thigh, leg and foot angles, then the 6 velocities.
OBSERVATION_LOW: tuple[float, ...] = (0.7, -0.2, -2.7, -2.7, -0.8, *(-5.0,) * 6)
OBSERVATION_HIGH: tuple[float, ...] = (1.5, 0.2, 0.0, 0.0, 0.8, *(5.0,) * 6)

# Hopper-v5 defaults.
RESET_NOISE_SCALE = 5e-3
HEALTHY_REWARD = 1.0
FORWARD_REWARD_WEIGHT = 1.0
CTRL_COST_WEIGHT = 1e-3
HEALTHY_STATE_RANGE = (-100.0, 100.0)
HEALTHY_Z_RANGE = (0.7, float("inf"))
HEALTHY_ANGLE_RANGE = (-0.2, 0.2)
OBS_VELOCITY_CLIP = 10.0
SPEED_THRESHOLD = 1.0
STANDSTILL_THRESHOLD = 0.05


def is_healthy(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """Gymnasium's ``Hopper-v5`` ``is_healthy`` for a batch of states ``[N, 6]``.

    Healthy means: torso height ``z`` in ``(0.7, inf)``, torso angle in
    ``(-0.2, 0.2)`` and every entry of ``state_vector()[2:]`` (``qpos[2:]`` and
    ``qvel``) in ``(-100, 100)``, all strict.

    Returns:
        Bool ``[N]``.
    """
    z, angle = qpos[:, 1], qpos[:, 2]
    low, high = HEALTHY_STATE_RANGE
    state = np.concatenate([qpos[:, 2:], qvel], axis=1)
    healthy_state = np.all((low < state) & (state < high), axis=1)
    healthy_z = (HEALTHY_Z_RANGE[0] < z) & (z < HEALTHY_Z_RANGE[1])
    healthy_angle = (HEALTHY_ANGLE_RANGE[0] < angle) & (angle < HEALTHY_ANGLE_RANGE[1])
    return healthy_state & healthy_z & healthy_angle


def forward_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``forward`` (App. E): 1 if the x-velocity ``> 1``, else 0."""
    return (td["next", "x_velocity"] > SPEED_THRESHOLD).to(torch.float32)


def backward_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``backward`` (App. E): 1 if the x-velocity ``< -1``, else 0."""
    return (td["next", "x_velocity"] < -SPEED_THRESHOLD).to(torch.float32)


def standstill_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``standstill`` (App. E): 1 if the x-velocity is in ``[-0.05, 0.05]``, else 0."""
    return (td["next", "x_velocity"].abs() <= STANDSTILL_THRESHOLD).to(torch.float32)


def standard_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``standard`` (App. E): gymnasium's ``Hopper-v5`` reward.

    ``healthy_reward * is_healthy + forward_weight * x_velocity - 1e-3 * sum(a^2)``
    on the raw action, with ``is_healthy`` of the next state equal to ``not
    ("next", "terminated")`` (Hopper-v5 terminates exactly when unhealthy).
    Computed in float64, returned in float32.
    """
    healthy = (~td["next", "terminated"]).to(torch.float64)
    x_velocity = td["next", "x_velocity"].to(torch.float64)
    ctrl_cost = CTRL_COST_WEIGHT * td["action"].to(torch.float64).square().sum(-1, keepdim=True)
    reward = HEALTHY_REWARD * healthy + FORWARD_REWARD_WEIGHT * x_velocity - ctrl_cost
    return reward.to(torch.float32)


TASK_REWARDS: dict[str, Callable[[TensorDictBase], torch.Tensor]] = {
    "forward": forward_reward,
    "backward": backward_reward,
    "standstill": standstill_reward,
    "standard": standard_reward,
}


class HopperEnv(BatchedMujocoEnv):
    """Batched Hopper (App. E), equal to gymnasium's ``Hopper-v5`` with default settings.

    Physics: gymnasium's ``hopper.xml``, ``frame_skip`` 4 (``dt = 0.008``).
    Initial state: ``qpos0`` and zero velocity plus ``U(-5e-3, 5e-3)`` noise on
    every coordinate. Observation (11, float32): ``qpos[1:]`` (torso height and
    angle, thigh, leg and foot angles) and ``qvel`` clipped to ``[-10, 10]``.
    Episodes terminate when the hopper becomes unhealthy (:func:`is_healthy`)
    and are truncated after :data:`MAX_STEPS` steps. The extra key
    ``"x_velocity"`` ``[N, 1]`` is ``(x_after - x_before) / dt``, gymnasium's
    ``info["x_velocity"]`` (rounded to float32; 0 for a frozen, done slot).

    Equivalence: ``qpos`` and ``qvel`` equal gymnasium's bitwise over whole
    episodes (see :class:`~torchrl_opc.envs.mujoco_batch.BatchedMujocoEnv`), so
    observations, termination, ``x_velocity`` equal gymnasium's up to the
    float32 rounding of the stored values, and the ``standard`` reward equals
    gymnasium's reward to float32 precision.

    Args:
        task: a key of :data:`TASK_REWARDS` (``"forward"``, ``"backward"``,
            ``"standstill"``, ``"standard"``), or ``None`` (reward always 0).
        num_envs: number of hoppers (the env's batch size).
        device: torch device of the returned tensors.
        num_threads: native threads stepping the simulations (default: all CPUs).

    Raises:
        ValueError: if ``task`` is unknown.

    Examples:
        >>> import torch
        >>> from torchrl_opc.envs.hopper import HopperEnv
        >>> env = HopperEnv("standard", num_envs=2, num_threads=1)
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> td["observation"].shape
        torch.Size([2, 11])
        >>> td["action"] = torch.zeros(2, 3)
        >>> td = env.step(td)
        >>> td["next", "x_velocity"].shape, td["next", "reward"].shape
        (torch.Size([2, 1]), torch.Size([2, 1]))
        >>> bool(td["next", "terminated"].any())
        False
    """

    ENV_NAME = "hopper"
    XML_FILE = "hopper.xml"
    FRAME_SKIP = FRAME_SKIP
    MAX_STEPS = MAX_STEPS
    OBSERVATION_LOW = OBSERVATION_LOW
    OBSERVATION_HIGH = OBSERVATION_HIGH
    TASK_REWARDS = TASK_REWARDS
    EXTRA_KEYS = ("x_velocity",)

    def _initial_state(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        scale = RESET_NOISE_SCALE
        qpos = self.model.qpos0 + self._uniform(-scale, scale, n, self.model.nq)
        qvel = self._uniform(-scale, scale, n, self.model.nv)
        return qpos, qvel

    def _observation(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        velocity = np.clip(qvel, -OBS_VELOCITY_CLIP, OBS_VELOCITY_CLIP)
        return np.concatenate([qpos[:, 1:], velocity], axis=1)

    def _terminal(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        return ~is_healthy(qpos, qvel)

    def _extras(
        self, qpos_before: np.ndarray, qpos: np.ndarray, qvel: np.ndarray
    ) -> dict[str, np.ndarray]:
        return {"x_velocity": (qpos[:, 0] - qpos_before[:, 0]) / self.dt}
