"""Any registered Gymnasium MuJoCo env (HalfCheetah, Walker2d, Ant, ...) on ``mujoco.batch``.

:class:`GymnasiumMujocoEnv` needs no code of its own per body: it reads the
model, frame skip, initial-state distribution, observation, termination,
reward and per-step ``info`` from the Gymnasium env itself. The physics of all
slots runs in one :class:`mujoco.batch.Batch` (native threads, GIL released);
then, slot by slot, Gymnasium's own ``step`` runs on that slot's ``MjData``
with its ``do_simulation`` replaced by "load the state the batch computed".
So every number the env returns is computed by Gymnasium's code from an
``MjData`` that is bitwise the one a Gymnasium env would hold.

:func:`gymnasium_mujoco_class` turns an env id into a subclass bound to it;
``torchrl_opc.envs.make_env`` does that for any id it is given.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium
import mujoco
import numpy as np
import torch
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from tensordict import TensorDictBase

from torchrl_opc.envs.mujoco_batch import BatchedMujocoEnv, gymnasium_asset_warnings_silenced

__all__ = [
    "ENV_REWARD_KEY",
    "GymnasiumMujocoEnv",
    "check_gymnasium_spaces",
    "gymnasium_mujoco_class",
    "standard_reward",
]

RewardFn = Callable[[TensorDictBase], torch.Tensor]

#: Extra key holding the Gymnasium env's own reward of each step (float32).
ENV_REWARD_KEY = "env_reward"
# Keys of the env's output that an ``info`` entry may not take.
_RESERVED_KEYS = frozenset(
    {"observation", "action", "reward", "done", "terminated", "truncated", "next"}
)
# Slots whose MjData are held at once while a chunk of live slots is stepped.
DEFAULT_CHUNK_SIZE = 64


def standard_reward(td: TensorDictBase) -> torch.Tensor:
    """Task ``standard``: the Gymnasium env's own reward, ``("next", "env_reward")``."""
    return td["next", ENV_REWARD_KEY].clone()


def check_gymnasium_spaces(env_id: str, env: gymnasium.Env) -> None:
    """Refuse a Gymnasium env whose spaces OPC's policies cannot act on.

    Supported: a flat ``Box`` observation of floats and a bounded flat ``Box``
    action (the policies are Gaussian MLPs on a state vector, squashed into a box).

    Raises:
        TypeError: for discrete (or any non-``Box``) action spaces and
            non-``Box`` (e.g. ``Dict``) observation spaces.
        ValueError: for image (or any non-flat, or integer) observations and
            for actions with infinite bounds.
    """
    action, obs = env.action_space, env.observation_space
    if not isinstance(action, gymnasium.spaces.Box):
        raise TypeError(
            f"env {env_id!r} has a {type(action).__name__} action space; only continuous "
            "Box actions are supported (OPC's policies are Gaussian over a bounded box)."
        )
    finite = np.isfinite(action.low).all() and np.isfinite(action.high).all()
    if len(action.shape) != 1 or not finite:
        raise ValueError(
            f"env {env_id!r} has actions of shape {action.shape} with bounds "
            f"[{action.low.min()}, {action.high.max()}]; only flat actions with finite "
            "bounds are supported (the policies' tanh output is mapped onto them)."
        )
    if not isinstance(obs, gymnasium.spaces.Box):
        raise TypeError(
            f"env {env_id!r} has a {type(obs).__name__} observation space; only flat Box "
            "observations (a state vector) are supported."
        )
    if len(obs.shape) != 1 or not np.issubdtype(obs.dtype, np.floating):
        raise ValueError(
            f"env {env_id!r} observes {obs.dtype} arrays of shape {obs.shape}; only flat "
            "float state vectors are supported, not images."
        )


def _scalar_info(env_id: str, info: dict[str, Any]) -> tuple[str, ...]:
    """The names of the scalar float entries of a step's ``info``."""
    keys = []
    for key, value in info.items():
        if np.ndim(value) == 0 and np.issubdtype(np.asarray(value).dtype, np.number):
            if key in _RESERVED_KEYS or key == ENV_REWARD_KEY:
                raise ValueError(
                    f"env {env_id!r} reports info[{key!r}], a name the env's output uses "
                    "itself; rename that info entry."
                )
            keys.append(key)
    return tuple(keys)


class GymnasiumMujocoEnv(BatchedMujocoEnv):
    """A registered Gymnasium MuJoCo env, ``num_envs`` at once (subclass per id).

    Build the class of an id with :func:`gymnasium_mujoco_class` (or simply
    ``make_env(env_id, ...)``). Each instance holds one Gymnasium env
    (``gymnasium.make(env_id).unwrapped``) and a persistent
    :class:`mujoco.batch.Batch` of its model, one simulation per slot.

    * **Step.** The actions (in ``[-1, 1]``, mapped affinely onto the Gymnasium
      action box; identity for the ``[-1, 1]`` boxes of the standard bodies) are
      written to ``ctrl``; the live slots are advanced ``frame_skip`` substeps
      in the batch, a chunk of slots at a time; then for each slot Gymnasium's
      ``step(action)`` runs on a copy of the slot's ``MjData`` from before the
      step, its ``do_simulation`` loading the batch's ``MjData`` from after it
      and calling ``mj_rnePostConstraint`` as Gymnasium does. Observation,
      reward, ``terminated`` and ``info`` are Gymnasium's own. Its reward is
      stored as the extra key ``"env_reward"``, and every scalar ``info``
      entry (``"x_velocity"``, ``"reward_ctrl"``, ...) as an extra key of its
      name: both are declared in the observation spec (0 at a reset and for a
      frozen slot), so a task can use any of them.
    * **Reset.** Each slot draws a seed from the env's generator and takes the
      initial state of Gymnasium's ``reset(seed=...)`` (its ``reset_model``:
      the env's own reset noise), then ``mj_forward`` as Gymnasium's
      ``set_state`` does. ``reset(td, seeds=...)`` and ``set_state=True`` work as
      in :class:`~torchrl_opc.envs.mujoco_batch.BatchedMujocoEnv`.
    * **Episodes** are truncated at the registration's ``max_episode_steps``
      (Gymnasium's ``TimeLimit``), counted by the env.

    Equivalence with Gymnasium (``test/test_gymnasium_mujoco.py``, whole
    episodes from the same states with the same actions): ``qpos`` and
    ``qvel`` bitwise, observations equal to Gymnasium's rounded to float32,
    bitwise, and so are rewards, ``info`` entries and ``terminated``, for
    HalfCheetah-v5, Walker2d-v5, Ant-v5 (its contact forces ``cfrc_ext``
    included: the ``MjData`` handed to Gymnasium is the simulation's whole
    ``MjData``, derived fields and contacts included) and Hopper-v5.

    What it assumes of the Gymnasium env, checked when the class is built
    (``ValueError`` otherwise): a ``MujocoEnv`` whose ``_step_mujoco_simulation``
    is Gymnasium's; a flat float ``Box`` observation and a bounded ``Box``
    action (:func:`check_gymnasium_spaces`); a registration with
    ``max_episode_steps`` and no additional wrappers; a ``reset_model`` that
    sets ``qpos`` and ``qvel`` only (as every Gymnasium MuJoCo env does); and,
    at every step, one ``do_simulation(action, frame_skip)`` call and no
    truncation of its own. Not checked: that ``step`` depends on the
    ``MjData`` and the action alone (no Python state carried between steps,
    no use of ``np_random`` in ``step``), as is true of Gymnasium's envs.

    Speed: the physics runs on ``num_threads`` native threads, but Gymnasium's
    Python ``step`` (and two copies of the ``MjData``, about 5 us each) runs
    once per live slot in the calling thread, so the env costs about 20-45 us
    of Python per slot-step (HalfCheetah to Ant) on top of the physics: see
    ``benchmarks/bench_gymnasium_envs.py``. Memory: about 0.2 MB per slot (the
    persistent batch keeps each slot's ``MjData``).

    Args:
        task: a task of the env id (``"standard"`` or one registered with
            :func:`~torchrl_opc.envs.register_task`), or ``None`` (reward 0).
        num_envs: number of simulations (the env's batch size).
        device: torch device of the returned tensors.
        num_threads: native threads stepping the simulations (default: all CPUs).
        chunk_size: live slots stepped in one batch call (their ``MjData``
            copies are held meanwhile).

    Examples:
        >>> import torch
        >>> from torchrl_opc.envs.gymnasium_mujoco import gymnasium_mujoco_class
        >>> cls = gymnasium_mujoco_class("Walker2d-v5", {})
        >>> cls.MAX_STEPS, cls.FRAME_SKIP, "x_velocity" in cls.EXTRA_KEYS
        (1000, 4, True)
        >>> env = cls(num_envs=3, num_threads=1)
        >>> _ = env.set_seed(0)
        >>> td = env.rollout(4)
        >>> td["next", "observation"].shape, td["next", "x_velocity"].shape
        (torch.Size([3, 4, 17]), torch.Size([3, 4, 1]))
    """

    GYM_ID: ClassVar[str]
    ACTION_LOW: ClassVar[np.ndarray]
    ACTION_HIGH: ClassVar[np.ndarray]
    INFO_KEYS: ClassVar[tuple[str, ...]]
    PERSISTENT = True

    def __init__(
        self,
        task: str | None = None,
        *,
        num_envs: int = 1,
        device: torch.device | str = "cpu",
        num_threads: int | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> None:
        self._gym = _make_unwrapped(self.GYM_ID)
        super().__init__(task, num_envs=num_envs, device=device, num_threads=num_threads)
        self.chunk_size = max(1, min(int(chunk_size), num_envs))
        self._scratch = [mujoco.MjData(self.model) for _ in range(self.chunk_size)]
        self._reset_data = self._gym.data  # Gymnasium's own MjData draws the initial states
        self._unit_actions = bool(
            (self.ACTION_LOW == -1.0).all() and (self.ACTION_HIGH == 1.0).all()
        )
        # [the slot whose Gymnasium step is running, its do_simulation calls]: a list,
        # as setting an attribute of a TorchRL env (an nn.Module) costs microseconds.
        self._stepping: list[int] = [-1, 0]
        # Gymnasium's do_simulation now loads the state the batch computed.
        self._gym._step_mujoco_simulation = self._load_stepped

    # ----------------------------------------------------------------- hooks
    def _load_model(self) -> mujoco.MjModel:
        return self._gym.model

    def _observation_dim(self) -> int:
        return int(self._gym.observation_space.shape[0])

    def _initial_state(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Gymnasium's ``reset(seed=s)`` states, ``s`` drawn from the env's generator."""
        seeds = torch.randint(0, 2**62, (n,), generator=self._generator).tolist()
        qpos, qvel = np.empty((n, self.model.nq)), np.empty((n, self.model.nv))
        self._gym.data = self._reset_data
        for k, seed in enumerate(seeds):
            self._gym.reset(seed=seed)
            qpos[k], qvel[k] = self._reset_data.qpos, self._reset_data.qvel
        return qpos, qvel

    def _start(self, ids: np.ndarray) -> None:
        self._sims.forward(ids)  # Gymnasium's set_state ends with mj_forward
        data = self._scratch[0]
        self._gym.data = data
        for i in ids.tolist():
            self._sims.get_data(i, data)
            self._obs[i] = self._gym._get_obs()
        for extra in self._extra.values():
            extra[ids] = 0.0

    def _advance(self, sel: slice | np.ndarray, action: np.ndarray) -> None:
        ids = np.arange(self.batch_size[0])[sel]
        if not self._unit_actions:
            low, high = self.ACTION_LOW, self.ACTION_HIGH
            action = low + (action + np.float32(1)) * ((high - low) / np.float32(2))
        self._ctrl[ids] = action
        gym, sims, scratch, stepping = self._gym, self._sims, self._scratch, self._stepping
        obs_rows, terminated_rows = self._obs, self._terminated
        extras = [(key, self._extra[key]) for key in self.INFO_KEYS]
        env_reward = self._extra[ENV_REWARD_KEY]
        for start in range(0, ids.size, self.chunk_size):
            chunk = ids[start : start + self.chunk_size]
            for k, i in enumerate(chunk.tolist()):
                sims.get_data(i, scratch[k])  # the MjData Gymnasium's step starts from
            sims.step(chunk, nstep=self.FRAME_SKIP)
            for k, i in enumerate(chunk.tolist()):
                gym.data = scratch[k]
                stepping[0], stepping[1] = i, 0
                obs, reward, terminated, truncated, info = gym.step(action[start + k])
                if stepping[1] != 1 or truncated:
                    raise ValueError(
                        f"env {self.GYM_ID!r}: its step called do_simulation "
                        f"{stepping[1]} times and returned truncated={truncated}; "
                        "supported: one do_simulation per step, time limits from the "
                        "registration's max_episode_steps only."
                    )
                obs_rows[i] = obs
                terminated_rows[i] = terminated
                env_reward[i] = reward
                for key, values in extras:
                    values[i] = info[key]

    def _load_stepped(self, ctrl: np.ndarray, n_frames: int) -> None:
        """Gymnasium's ``_step_mujoco_simulation``, with the physics already done by the batch."""
        i = self._stepping[0]
        if n_frames != self.FRAME_SKIP or not np.array_equal(
            np.asarray(ctrl, dtype=np.float64), self._ctrl[i]
        ):
            raise ValueError(
                f"env {self.GYM_ID!r}: its step called do_simulation with other controls or "
                f"another frame count ({n_frames}) than its action and frame_skip "
                f"({self.FRAME_SKIP}); that is not supported."
            )
        self._stepping[1] += 1
        self._sims.get_data(i, self._gym.data)
        mujoco.mj_rnePostConstraint(self._gym.model, self._gym.data)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close the Gymnasium env, then this env."""
        self._gym.close()
        super().close(raise_if_closed=raise_if_closed)


def _make_unwrapped(env_id: str) -> MujocoEnv:
    """``gymnasium.make(env_id).unwrapped``, without rendering."""
    with gymnasium_asset_warnings_silenced():
        return gymnasium.make(env_id, disable_env_checker=True).unwrapped


def gymnasium_mujoco_class(
    env_id: str, task_rewards: dict[str, RewardFn]
) -> type[GymnasiumMujocoEnv]:
    """The :class:`GymnasiumMujocoEnv` subclass of a registered Gymnasium MuJoCo env id.

    Builds one Gymnasium env to read and check what the class needs (see
    :class:`GymnasiumMujocoEnv` for what is supported): its frame skip, action
    box, time limit and the scalar entries of its step ``info``.

    Args:
        env_id: a registered Gymnasium id whose env is a ``MujocoEnv``
            (``"HalfCheetah-v5"``, ``"Ant-v5"``, a user's own).
        task_rewards: the env's tasks by name; the class keeps this dict (tasks
            added to it later are tasks of the class too).

    Raises:
        ValueError: if the id is not registered or its env is not supported.
        TypeError: for unsupported action or observation spaces.
    """
    spec = gymnasium.spec(env_id)
    if spec.max_episode_steps is None:
        raise ValueError(
            f"env {env_id!r} is registered without max_episode_steps; register it with "
            "one (the episodes' length)."
        )
    if spec.additional_wrappers:
        raise ValueError(
            f"env {env_id!r} is registered with additional wrappers "
            f"{[w.name for w in spec.additional_wrappers]}; only the bare env is supported."
        )
    env = _make_unwrapped(env_id)
    try:
        if not isinstance(env, MujocoEnv):
            raise ValueError(f"env {env_id!r} is a {type(env).__name__}, not a MujocoEnv.")
        if type(env)._step_mujoco_simulation is not MujocoEnv._step_mujoco_simulation:
            raise ValueError(
                f"env {env_id!r} overrides _step_mujoco_simulation; only Gymnasium's own "
                "simulation step is supported."
            )
        check_gymnasium_spaces(env_id, env)
        _check_reset_sets_qpos_qvel_only(env_id, env)
        _, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        info_keys = _scalar_info(env_id, info)
        attrs = {
            "GYM_ID": env_id,
            "ENV_NAME": env_id,
            "FRAME_SKIP": int(env.frame_skip),
            "MAX_STEPS": int(spec.max_episode_steps),
            "ACTION_LOW": env.action_space.low.astype(np.float32),
            "ACTION_HIGH": env.action_space.high.astype(np.float32),
            "INFO_KEYS": info_keys,
            "EXTRA_KEYS": (ENV_REWARD_KEY, *info_keys),
            "TASK_REWARDS": task_rewards,
            "__module__": __name__,
            "__doc__": f"Gymnasium's {env_id!r}, batched (see :class:`GymnasiumMujocoEnv`).",
        }
    finally:
        env.close()
    name = "".join(ch for ch in env_id.title() if ch.isalnum()) + "BatchedEnv"
    return type(name, (GymnasiumMujocoEnv,), attrs)


def _check_reset_sets_qpos_qvel_only(env_id: str, env: MujocoEnv) -> None:
    """Raise unless Gymnasium's reset is ``mj_resetData``, ``qpos``/``qvel``, ``mj_forward``."""
    env.reset(seed=0)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    size = mujoco.mj_stateSize(env.model, spec)
    expected, got = np.empty(size), np.empty(size)
    data = mujoco.MjData(env.model)
    data.qpos[:], data.qvel[:] = env.data.qpos, env.data.qvel
    mujoco.mj_forward(env.model, data)
    mujoco.mj_getState(env.model, data, expected, spec)
    mujoco.mj_getState(env.model, env.data, got, spec)
    if not np.array_equal(expected, got):
        raise ValueError(
            f"env {env_id!r}: its reset_model sets more of the simulation state than qpos and "
            "qvel (controls, activations, mocap bodies, ...); that is not supported."
        )
