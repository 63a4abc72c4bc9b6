"""Mountain Car Continuous (App. E) as a batched, pure-torch TorchRL env, and its tasks.

The dynamics reproduce gymnasium's ``MountainCarContinuous-v0`` step for step,
down to the float32 bits of the observations. Gymnasium keeps its state as
numpy scalars, so its arithmetic precision depends on where a number comes from:

* the state right after ``reset`` is float64 (``np.array([uniform, 0])``), so the
  first step of an episode runs in float64; every later step starts from the
  float32 state that the previous step stored, and runs in float32;
* ``force = min(max(action, -1.0), 1.0)`` is the float32 action when it is in
  range but the Python float ``-1.0`` or ``1.0`` when it is clipped, so a clipped
  action's force term ``force * power - 0.0025 * cos(3 * position)`` is computed
  in float64 and an in-range one in float32 (NEP 50: a Python float meeting a
  numpy float32 is converted to float32 first, comparisons included: the goal
  test of a float32 position is ``position >= float32(0.45)``, 0.449999988).

:func:`gym_step` computes in float64 and rounds to float32 exactly where
gymnasium's numpy scalars would (float64 has more than twice float32's precision,
so rounding each float64 ``+``, ``-``, ``*`` to float32 equals the float32
operation). The only possible mismatch left is ``torch.cos`` against ``math.cos``
differing by one float64 ulp where that flips a float32 rounding, which is
astronomically rare.

Tasks (App. E, "Mountain Car Continuous") are functions of one stored
transition, see :data:`TASK_REWARDS`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_opc.envs._seeds import check_env_task, check_seeds

MAX_STEPS: int = 999
OBSERVATION_LOW: tuple[float, ...] = (-1.2, -0.07)
OBSERVATION_HIGH: tuple[float, ...] = (0.6, 0.07)
ACTION_DIM: int = 1

MIN_ACTION = -1.0
MAX_ACTION = 1.0
MIN_POSITION = -1.2
MAX_POSITION = 0.6
MAX_SPEED = 0.07
POWER = 0.0015
GRAVITY = 0.0025
GOAL_POSITION = 0.45
GOAL_VELOCITY = 0.0
LEFT_GOAL_POSITION = -1.1
GOAL_REWARD = 100.0
CONTROL_COST = 0.1
MIN_HEIGHT = 0.2
RESET_LOW = -0.6
RESET_HIGH = -0.4


def _f32(value: float) -> float:
    """The float64 value of ``value`` rounded to float32."""
    return torch.tensor(value, dtype=torch.float32).item()


def _round32(x: torch.Tensor) -> torch.Tensor:
    """Round a float64 tensor to float32 precision, keeping it float64."""
    return x.to(torch.float32).to(torch.float64)


POWER_F32 = _f32(POWER)
GOAL_POSITION_F32 = _f32(GOAL_POSITION)


def gym_step(
    position: torch.Tensor, velocity: torch.Tensor, action: torch.Tensor, exact: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of gymnasium's ``Continuous_MountainCarEnv.step`` for a batch of cars.

    Args:
        position: float64 positions ``[N]``.
        velocity: float64 velocities ``[N]``.
        action: float32 raw actions ``[N]`` (clipped to ``[-1, 1]`` here).
        exact: bool ``[N]``, ``True`` where the state is gymnasium's float64
            reset state (first step of an episode), ``False`` where it is the
            float32 state stored by a previous step.

    Returns:
        The next position and velocity (float64 tensors holding float32 values,
        as gymnasium stores them) and the bool termination flag
        (``position >= 0.45 and velocity >= 0``), each ``[N]``.
    """
    a = action.to(torch.float64)
    clipped = (a < MIN_ACTION) | (a > MAX_ACTION)
    force_term = torch.where(
        clipped, a.clamp(MIN_ACTION, MAX_ACTION) * POWER, _round32(a * POWER_F32)
    )
    angle = 3.0 * position
    gravity = GRAVITY * torch.cos(torch.where(exact, angle, _round32(angle)))
    dv = torch.where(clipped, force_term - gravity, _round32(force_term - _round32(gravity)))
    velocity = torch.where(exact, velocity + dv, _round32(velocity + _round32(dv)))
    # The clamp value 0.07 enters the float32 position update as float32(0.07).
    velocity = velocity.clamp(-MAX_SPEED, MAX_SPEED)
    velocity = torch.where(exact, velocity, _round32(velocity))
    position = position + velocity
    position = torch.where(exact, position, _round32(position))
    position = position.clamp(MIN_POSITION, MAX_POSITION)
    velocity = torch.where((position == MIN_POSITION) & (velocity < 0), 0.0, velocity)
    at_goal = torch.where(
        exact, position >= GOAL_POSITION, _round32(position) >= GOAL_POSITION_F32
    ) & (velocity >= GOAL_VELOCITY)
    return _round32(position), _round32(velocity), at_goal


def height(position: torch.Tensor) -> torch.Tensor:
    """Gymnasium's track height ``sin(3 p) * 0.45 + 0.55`` (the car's z-coordinate)."""
    return torch.sin(3 * position) * 0.45 + 0.55


def _control_cost(td: TensorDictBase) -> torch.Tensor:
    """Gymnasium's control penalty ``0.1 * a^2`` on the raw (unclipped) action, float64."""
    return CONTROL_COST * td["action"].to(torch.float64).square()


def standard_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``standard`` (App. E): gymnasium's own reward.

    ``+100`` on the terminal transition (position ``>= 0.45``, velocity ``>= 0``, read
    from ``("next", "terminated")``), minus ``0.1 * a^2`` every step.
    """
    goal = td["next", "terminated"].to(torch.float64)
    return (GOAL_REWARD * goal - _control_cost(td)).to(torch.float32)


def left_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``left`` (App. E): ``standard`` with the goal on the left peak, position ``<= -1.1``.

    Episodes end only at the standard goal or by time (App. E), so reaching the
    left goal cannot end the episode the way the right goal does. To pay it once
    per episode, as ``standard`` does, the env carries a per-step flag
    ``"left_visited"`` (the car has been at the left goal during this episode)
    and ``+100`` is paid on the transition that sets it; ``0.1 * a^2`` is
    subtracted every step. The flag is stored with every transition, so the
    reward stays recomputable from a reward-free collection.
    """
    reached = td["next", "left_visited"] & ~td["left_visited"]
    return (GOAL_REWARD * reached.to(torch.float64) - _control_cost(td)).to(torch.float32)


def height_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``height`` (App. E): dense ``h^2`` of the next state's height ``h`` if ``h >= 0.2``."""
    h = height(td["next", "observation"][..., :1].to(torch.float64))
    return torch.where(h >= MIN_HEIGHT, h.square(), 0.0).to(torch.float32)


def speed_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``speed`` (App. E): dense ``v^2`` of the next state's velocity."""
    return td["next", "observation"][..., 1:].to(torch.float64).square().to(torch.float32)


TASK_REWARDS: dict[str, Callable[[TensorDictBase], torch.Tensor]] = {
    "standard": standard_reward,
    "left": left_reward,
    "height": height_reward,
    "speed": speed_reward,
}


class MountainCarEnv(EnvBase):
    """Batched Mountain Car Continuous (App. E), equal to gymnasium's ``MountainCarContinuous-v0``.

    ``num_envs`` cars are stepped together in pure torch. The observation is the raw
    ``(position, velocity)`` in float32; the action is the float32 acceleration,
    clipped to ``[-1, 1]`` as gymnasium does (the control penalty of ``standard`` and
    ``left`` uses the raw action, as gymnasium's reward does). Episodes terminate at
    the standard goal (position ``>= 0.45`` and velocity ``>= 0``) and are truncated
    after :data:`MAX_STEPS` steps, for every task. A done car stays frozen (same
    observation, reward 0, done) until it is reset. Initial positions are drawn
    uniformly in ``[-0.6, -0.4]`` (velocity 0) from the env's ``torch.Generator``,
    or one per slot from its own seed with ``reset(td, seeds=...)`` (one int per
    reset slot, in slot order; each drawn as a 1-car env seeded with it would).

    The state is kept inside the env in float64, with gymnasium's precision
    rules (see the module docstring). To start cars from given states, pass a
    float64 ``"state"`` entry ``[num_envs, 2]`` to ``reset`` with ``set_state=True``;
    only the slots selected by ``"_reset"`` (all by default) take it, and their next
    step runs in float64 like gymnasium's first step after ``reset``.

    Args:
        task: a key of :data:`TASK_REWARDS`, or ``None`` for the reward-free env
            (reward always 0).
        num_envs: number of cars (the env's batch size).
        device: torch device of the env.

    Raises:
        ValueError: if ``task`` is unknown.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.envs.mountain_car import MountainCarEnv
        >>> env = MountainCarEnv("speed", num_envs=3)
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(10)
        >>> rollout["next", "observation"].shape
        torch.Size([3, 10, 2])
        >>> rollout["next", "reward"].shape
        torch.Size([3, 10, 1])
        >>> state = torch.tensor([[-0.5, 0.0], [0.44, 0.07], [-1.2, 0.0]], dtype=torch.float64)
        >>> td = env.reset(TensorDict(state=state, batch_size=[3]), set_state=True)
        >>> td["action"] = torch.ones(3, 1)
        >>> env.step(td)["next", "terminated"].squeeze(-1)
        tensor([False,  True, False])
    """

    MAX_STEPS: int = MAX_STEPS
    EXTRA_KEYS: tuple[str, ...] = ("left_visited",)
    OBSERVATION_LOW: tuple[float, ...] = OBSERVATION_LOW
    OBSERVATION_HIGH: tuple[float, ...] = OBSERVATION_HIGH
    batch_locked = True
    _supports_set_state = True

    def __init__(
        self, task: str | None = None, *, num_envs: int = 1, device: torch.device | str = "cpu"
    ) -> None:
        check_env_task("mountain_car", task, TASK_REWARDS)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.task = task
        self.max_steps = MAX_STEPS
        self._reward_fn = TASK_REWARDS[task] if task is not None else None
        self._make_specs()
        n, dev = num_envs, self.device
        self._state = torch.zeros(n, 2, dtype=torch.float64, device=dev)
        self._exact = torch.ones(n, dtype=torch.bool, device=dev)
        self._steps = torch.zeros(n, dtype=torch.int64, device=dev)
        self._terminated = torch.zeros(n, dtype=torch.bool, device=dev)
        self._left_visited = torch.zeros(n, dtype=torch.bool, device=dev)
        self._truncated = torch.zeros(n, dtype=torch.bool, device=dev)
        self._generator = torch.Generator(device=dev)
        self._set_seed(None)  # a fresh seed, without drawing from the global RNG

    def _make_specs(self) -> None:
        shape, dev = self.batch_size, self.device
        flag = Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=dev)
        self.observation_spec = Composite(
            observation=Bounded(
                low=torch.tensor(OBSERVATION_LOW).expand(*shape, 2),
                high=torch.tensor(OBSERVATION_HIGH).expand(*shape, 2),
                shape=(*shape, 2),
                dtype=torch.float32,
                device=dev,
            ),
            left_visited=flag.clone(),
            shape=shape,
        )
        self.action_spec = Bounded(
            low=MIN_ACTION, high=MAX_ACTION, shape=(*shape, 1), dtype=torch.float32, device=dev
        )
        self.reward_spec = Unbounded(shape=(*shape, 1), dtype=torch.float32, device=dev)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=shape
        )

    @property
    def state(self) -> torch.Tensor:
        """The cars' float64 ``(position, velocity)`` state ``[num_envs, 2]`` (a copy)."""
        return self._state.clone()

    def _done_td(self, observation: torch.Tensor) -> TensorDict:
        terminated, truncated = self._terminated.unsqueeze(-1), self._truncated.unsqueeze(-1)
        return TensorDict(
            observation=observation,
            left_visited=self._left_visited.unsqueeze(-1).clone(),
            done=terminated | truncated,
            terminated=terminated,
            truncated=truncated,
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is None:
            reset = torch.ones(self.batch_size, dtype=torch.bool, device=self.device)
        reset = reset.reshape(self.batch_size)
        if kwargs.get("set_state", False):
            if tensordict is None or "state" not in tensordict.keys():
                raise KeyError('reset(set_state=True) needs a float64 "state" entry [N, 2].')
            new_state = tensordict["state"].to(self.device, torch.float64)
        elif kwargs.get("seeds") is not None:
            seeds = check_seeds(kwargs["seeds"], int(reset.sum()))
            position = torch.zeros(self.batch_size, dtype=torch.float64, device=self.device)
            position[reset] = self._seeded_positions(seeds)
            new_state = torch.stack([position, torch.zeros_like(position)], -1)
        else:
            position = self._initial_positions(self.batch_size[0])
            new_state = torch.stack([position, torch.zeros_like(position)], -1)
        self._state = torch.where(reset.unsqueeze(-1), new_state, self._state)
        self._exact = self._exact | reset
        self._steps = torch.where(reset, 0, self._steps)
        self._terminated = self._terminated & ~reset
        self._truncated = self._truncated & ~reset
        at_left = self._state[:, 0] <= LEFT_GOAL_POSITION
        self._left_visited = torch.where(reset, at_left, self._left_visited)
        return self._done_td(self._state.to(torch.float32))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"]
        active = ~(self._terminated | self._truncated)
        partial = tensordict.get("_step", None)
        if partial is not None:
            active = active & partial.reshape(self.batch_size)
        observation = self._state.to(torch.float32)
        left_visited = self._left_visited.unsqueeze(-1).clone()
        position, velocity, at_goal = gym_step(
            self._state[:, 0], self._state[:, 1], action[:, 0], self._exact
        )
        self._state = torch.where(
            active.unsqueeze(-1), torch.stack([position, velocity], -1), self._state
        )
        self._exact = self._exact & ~active
        self._steps = self._steps + active
        self._terminated = self._terminated | (active & at_goal)
        self._truncated = self._truncated | (active & (self._steps >= MAX_STEPS))
        self._left_visited = self._left_visited | (active & (position <= LEFT_GOAL_POSITION))
        out = self._done_td(self._state.to(torch.float32))
        if self._reward_fn is None:
            reward = torch.zeros(*self.batch_size, 1, dtype=torch.float32, device=self.device)
        else:
            transition = TensorDict(
                {
                    "observation": observation,
                    "left_visited": left_visited,
                    "action": action,
                    "next": out.select("observation", "left_visited", "terminated"),
                },
                batch_size=self.batch_size,
            )
            reward = torch.where(active.unsqueeze(-1), self._reward_fn(transition), 0.0)
        out["reward"] = reward
        return out

    def _initial_positions(self, n: int) -> torch.Tensor:
        """``n`` float64 initial positions ``U(RESET_LOW, RESET_HIGH)`` from the env's generator."""
        u = torch.rand(n, generator=self._generator, dtype=torch.float64, device=self.device)
        return RESET_LOW + (RESET_HIGH - RESET_LOW) * u

    def _seeded_positions(self, seeds: np.ndarray) -> torch.Tensor:
        """One initial position per seed, each drawn as ``_initial_positions(1)`` from it."""
        saved = self._generator.get_state()
        try:
            positions = []
            for seed in seeds.tolist():
                self._generator.manual_seed(seed)
                positions.append(self._initial_positions(1))
        finally:
            self._generator.set_state(saved)
        return torch.cat(positions) if positions else torch.zeros(0, dtype=torch.float64)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(seed)
