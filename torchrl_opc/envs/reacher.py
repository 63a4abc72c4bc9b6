"""Reacher (App. E): gymnasium's ``Reacher-v5`` without target observations, and its tasks.

The physics and initial states are gymnasium's ``Reacher-v5`` (the target is
still placed as gymnasium's ``reset`` places it, so the physics stay the same),
but the observation keeps only the arm: ``(cos q0, cos q1, sin q0, sin q1,
qdot0, qdot1)``, gymnasium's order without the target entries.

Tasks (App. E, "Reacher") are binary rewards on the kinematics of the fingertip
in the next state, which are analytic functions of the observation
(:func:`fingertip_kinematics`), so rewards are recomputable from stored
observations. Write the fingertip, relative to the arm's base in the plane, as
``p = r e_r`` and its velocity as ``v = v_r e_r + v_t e_t``, with ``e_t`` the
counter-clockwise tangent (seen from above, MuJoCo's ``+z``). The paper leaves
the units open; they were chosen from the kinematics of the paper's random
policies (MLP 6-32-32-2, ELU, ``tanh`` output, weights ``U(-2.5, 2.5)``,
observations normalized with the bounds below, deterministic actions), which
spin the arm fast (median ``|qdot0|`` about 40 rad/s) with the elbow mostly
folded against its joint limit:

* ``speed``: ``|v| > 6`` m/s. About a third of random policies are ever that fast
  (it needs the arm extended, rotating at about 30 rad/s).
* ``clockwise`` / ``c-clockwise``: ``v_t < -1`` / ``v_t > 1`` m/s, the tangential
  component of the linear velocity. About three quarters of random policies
  score, few for long. The angular velocity ``v_t / r`` in rad/s was rejected: a
  quarter of random policies already scored at least 48 of 50 with it, and
  near the folded pose (``r`` down to 0.018 m) it amplifies elbow jitter.
* ``radial``: ``v_r / 0.2 m > 3``, the radial velocity measured in strokes per
  second, a stroke being the arm's radial range ``(0.1 + 0.11) - (0.11 - 0.1) =
  0.2`` m (fully extended minus fully folded); the threshold is ``v_r > 0.6``
  m/s. In m/s no random policy ever exceeds 3 (the 99th percentile is
  1.8 m/s), and ``v_r / r`` rewards jitter of the folded elbow.

``test/test_mujoco_envs.py`` checks that random policies score on every task.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_opc.envs.mujoco_batch import BatchedMujocoEnv

__all__ = ["ReacherEnv", "TASK_REWARDS", "fingertip_kinematics", "polar_velocity"]

MAX_STEPS: int = 50
FRAME_SKIP: int = 2
ACTION_DIM: int = 2
OBSERVATION_LOW: tuple[float, ...] = (-1.0, -1.0, -1.0, -1.0, -5.0, -5.0)
OBSERVATION_HIGH: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 5.0, 5.0)

# reacher.xml: body1 sits 0.1 along link 0; the fingertip body 0.11 along link 1.
LINK0_LENGTH = 0.1
FINGERTIP_DISTANCE = 0.11
RADIAL_STROKE = (LINK0_LENGTH + FINGERTIP_DISTANCE) - (FINGERTIP_DISTANCE - LINK0_LENGTH)
# Reacher-v5 reset: qpos0 + U(-0.1, 0.1) on every coordinate, then the target
# uniform in the disc of radius 0.2 (rejection sampling in the square);
# velocities U(-0.005, 0.005), the target's 0.
POSITION_NOISE = 0.1
TARGET_RADIUS = 0.2
VELOCITY_NOISE = 0.005

SPEED_THRESHOLD = 6.0  # m/s
TANGENTIAL_THRESHOLD = 1.0  # m/s
RADIAL_THRESHOLD = 3.0  # strokes (0.2 m) per second


def fingertip_kinematics(observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Fingertip position and linear velocity in the arm's plane, from the observation.

    With joint angles ``q0, q1`` and velocities ``w0, w1``, the fingertip relative
    to the arm's base is ``p = 0.1 u(q0) + 0.11 u(q0 + q1)`` with
    ``u(a) = (cos a, sin a)``, and ``v = 0.1 w0 u'(q0) + 0.11 (w0 + w1) u'(q0 + q1)``
    with ``u'(a) = (-sin a, cos a)``: MuJoCo's ``xpos`` (minus the base's) and
    linear velocity of the ``fingertip`` body, in m and m/s.

    Args:
        observation: ``[..., 6]`` ``(cos q0, cos q1, sin q0, sin q1, w0, w1)``.

    Returns:
        ``(position, velocity)``, float64 ``[..., 2]`` each.
    """
    c0, c1, s0, s1, w0, w1 = observation.to(torch.float64).unbind(-1)
    c01 = c0 * c1 - s0 * s1
    s01 = s0 * c1 + c0 * s1
    w01 = w0 + w1
    x = LINK0_LENGTH * c0 + FINGERTIP_DISTANCE * c01
    y = LINK0_LENGTH * s0 + FINGERTIP_DISTANCE * s01
    vx = -LINK0_LENGTH * s0 * w0 - FINGERTIP_DISTANCE * s01 * w01
    vy = LINK0_LENGTH * c0 * w0 + FINGERTIP_DISTANCE * c01 * w01
    return torch.stack([x, y], -1), torch.stack([vx, vy], -1)


def polar_velocity(observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Speed, radial and tangential velocity of the fingertip (m/s), float64 ``[..., 1]``.

    ``radial = v . p / |p|`` (positive when extending) and ``tangential =
    (p x v)_z / |p|`` (positive counter-clockwise seen from above). The
    fingertip never comes closer than 0.01 m to the base, so ``|p| > 0``.
    """
    position, velocity = fingertip_kinematics(observation)
    r = position.norm(dim=-1, keepdim=True)
    speed = velocity.norm(dim=-1, keepdim=True)
    radial = (position * velocity).sum(-1, keepdim=True) / r
    cross = position[..., :1] * velocity[..., 1:] - position[..., 1:] * velocity[..., :1]
    return speed, radial, cross / r


def speed_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``speed`` (App. E): 1 if the fingertip's speed ``> 6`` m/s, else 0."""
    speed, _, _ = polar_velocity(td["next", "observation"])
    return (speed > SPEED_THRESHOLD).to(torch.float32)


def clockwise_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``clockwise`` (App. E): 1 if the tangential velocity ``< -1`` m/s, else 0."""
    _, _, tangential = polar_velocity(td["next", "observation"])
    return (tangential < -TANGENTIAL_THRESHOLD).to(torch.float32)


def counter_clockwise_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``c-clockwise`` (App. E): 1 if the tangential velocity ``> 1`` m/s, else 0."""
    _, _, tangential = polar_velocity(td["next", "observation"])
    return (tangential > TANGENTIAL_THRESHOLD).to(torch.float32)


def radial_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``radial`` (App. E): 1 if the radial velocity ``> 3`` strokes/s (0.6 m/s), else 0."""
    _, radial, _ = polar_velocity(td["next", "observation"])
    return (radial / RADIAL_STROKE > RADIAL_THRESHOLD).to(torch.float32)


TASK_REWARDS: dict[str, Callable[[TensorDictBase], torch.Tensor]] = {
    "speed": speed_reward,
    "clockwise": clockwise_reward,
    "c-clockwise": counter_clockwise_reward,
    "radial": radial_reward,
}


class ReacherEnv(BatchedMujocoEnv):
    """Batched Reacher (App. E): gymnasium's ``Reacher-v5`` physics, target unobserved.

    Physics: gymnasium's ``reacher.xml``, ``frame_skip`` 2 (``dt = 0.02``).
    Initial state as gymnasium's ``reset``: arm angles ``U(-0.1, 0.1)``, the
    (unobserved, motionless) target uniform in the disc of radius 0.2, arm
    velocities ``U(-0.005, 0.005)``. Observation (6, float32): ``(cos q0, cos q1,
    sin q0, sin q1, qdot0, qdot1)``. No termination; truncation after
    :data:`MAX_STEPS` steps. Tasks and their units: see the module docstring.

    Equivalence: ``qpos`` and ``qvel`` equal gymnasium's bitwise over whole
    episodes, the solver's warm start of the elbow's joint-limit constraint
    included (see :class:`~torchrl_opc.envs.mujoco_batch.BatchedMujocoEnv`), so
    the observation equals gymnasium's (its arm entries) rounded to float32.

    Args:
        task: a key of :data:`TASK_REWARDS` (``"speed"``, ``"clockwise"``,
            ``"c-clockwise"``, ``"radial"``), or ``None`` (reward always 0).
        num_envs: number of arms (the env's batch size).
        device: torch device of the returned tensors.
        num_threads: native threads stepping the simulations (default: all CPUs).

    Raises:
        ValueError: if ``task`` is unknown.

    Examples:
        >>> from torchrl_opc.envs.reacher import ReacherEnv
        >>> env = ReacherEnv("speed", num_envs=3, num_threads=1)
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(50)
        >>> rollout["next", "observation"].shape
        torch.Size([3, 50, 6])
        >>> rollout["next", "truncated"][:, -1].all().item()
        True
    """

    ENV_NAME = "reacher"
    XML_FILE = "reacher.xml"
    FRAME_SKIP = FRAME_SKIP
    MAX_STEPS = MAX_STEPS
    OBSERVATION_LOW = OBSERVATION_LOW
    OBSERVATION_HIGH = OBSERVATION_HIGH
    TASK_REWARDS = TASK_REWARDS

    def _initial_state(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        qpos = self.model.qpos0 + self._uniform(-POSITION_NOISE, POSITION_NOISE, n, self.model.nq)
        todo = np.arange(n)
        while todo.size:
            goal = self._uniform(-TARGET_RADIUS, TARGET_RADIUS, todo.size, 2)
            inside = np.linalg.norm(goal, axis=1) < TARGET_RADIUS
            qpos[todo[inside], 2:] = goal[inside]
            todo = todo[~inside]
        qvel = self._uniform(-VELOCITY_NOISE, VELOCITY_NOISE, n, self.model.nv)
        qvel[:, 2:] = 0.0
        return qpos, qvel

    def _observation(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        angles = qpos[:, :2]
        return np.concatenate([np.cos(angles), np.sin(angles), qvel[:, :2]], axis=1)
