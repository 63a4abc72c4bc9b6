"""Many MuJoCo simulations of one gymnasium model stepped at once, as one TorchRL env (App. E).

:class:`BatchedMujocoEnv` is the shared base of the Reacher and Hopper envs. It
loads gymnasium's own XML file, keeps one simulation per env slot in a
:class:`mujoco.batch.Batch` (MuJoCo's native thread pool, which steps the
simulations with the GIL released) and reproduces gymnasium's ``MujocoEnv``
step: write the action to ``ctrl``, then ``frame_skip`` calls to ``mj_step``.
Subclasses only say how initial states are drawn, what is observed and when an
episode terminates.
"""

from __future__ import annotations

import abc
import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from typing import ClassVar

import gymnasium
import mujoco
import mujoco.batch
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_opc._checks import check_positive_int
from torchrl_opc.envs._seeds import check_env_task, check_seeds

__all__ = ["BatchedMujocoEnv", "gymnasium_model"]

RewardFn = Callable[[TensorDictBase], torch.Tensor]


# MuJoCo deprecations in the XML files gymnasium ships (HalfCheetah's settotalmass): its
# models, not the user's, so not the user's warnings to read
GYMNASIUM_ASSET_DEPRECATIONS = ("'settotalmass' is deprecated",)


@contextlib.contextmanager
def gymnasium_asset_warnings_silenced() -> Iterator[None]:
    """Compile gymnasium's models without MuJoCo's warnings about gymnasium's own XML.

    Any other MuJoCo warning still reaches the previous handler (MuJoCo's own
    ``MuJoCo warning: ...`` line on stderr when none was set).
    """
    previous = mujoco.get_mju_user_warning()

    def handler(message: str) -> None:
        if any(known in message for known in GYMNASIUM_ASSET_DEPRECATIONS):
            return
        if previous is not None:
            previous(message)
        else:
            print(f"MuJoCo warning: {message}", file=sys.stderr)

    mujoco.set_mju_user_warning(handler)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def gymnasium_model(xml_file: str) -> mujoco.MjModel:
    """Compile one of gymnasium's MuJoCo models (``"reacher.xml"``, ``"hopper.xml"``).

    Args:
        xml_file: file name inside gymnasium's ``envs/mujoco/assets`` folder.

    Returns:
        The model, exactly as gymnasium's ``MujocoEnv`` compiles it.
    """
    assets = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets")
    with gymnasium_asset_warnings_silenced():
        return mujoco.MjModel.from_xml_path(os.path.join(assets, xml_file))


def _default_num_threads() -> int:
    """The CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


class BatchedMujocoEnv(EnvBase):
    """Base of the batched MuJoCo envs (App. E): ``num_envs`` gymnasium simulations at once.

    Each env slot is one simulation of gymnasium's model, stored as a row of
    MuJoCo's full integration state (``mjSTATE_INTEGRATION``: time, ``qpos``,
    ``qvel``, controls *and* the constraint solver's warm start
    ``qacc_warmstart``) in a :class:`mujoco.batch.Batch`. A step writes the
    clipped actions to ``ctrl`` and advances the live slots by ``FRAME_SKIP``
    calls to ``mj_step`` on ``num_threads`` native threads; a reset is MuJoCo's
    ``mj_resetData`` followed by writing ``qpos`` and ``qvel``, as gymnasium's
    ``reset``/``set_state`` do. MuJoCo documents the batch as bit-identical to a
    loop over one ``MjData`` per simulation, at any thread count.

    Equivalence with gymnasium (tested in ``test/test_mujoco_envs.py``): from
    the same state and with the same actions, ``qpos`` and ``qvel`` equal
    gymnasium's **bitwise** over whole episodes, for Reacher and Hopper alike,
    so the float32 observations equal gymnasium's float64 observations rounded
    to float32, bitwise. This holds because the solver's warm start is part of
    the stored state. (The alternative of one ``mujoco.rollout.rollout`` call per
    env step cannot chain it: ``rollout`` accepts an ``initial_warmstart`` but
    returns only the ``mjSTATE_FULLPHYSICS`` state, which excludes it. Every step
    then starts the solver cold, which moved Reacher's states (its elbow's joint
    limit is an active constraint) by up to 3e-7 over 50 steps of the paper's
    random policies, and Hopper's by up to 1e-13: close, but not bitwise.)
    Actions outside ``[-1, 1]`` are clipped, which is exactly MuJoCo's own clamp
    of ``ctrl`` to the models' ``ctrlrange`` that gymnasium relies on; the reward
    functions receive the raw action, as gymnasium's rewards do.

    Per step, the env does O(live slots) work only: done slots cost no
    physics. Speed against the open-loop ceiling and against Python threads
    over one ``MjData`` per slot: ``benchmarks/README.md``.

    A slot that is done (terminated or truncated) is frozen: it is not
    simulated, keeps its observation, pays reward 0 and stays done until it is
    reset (through ``"_reset"`` or a full reset). Episodes are truncated after
    ``MAX_STEPS`` steps, counted by the env.

    Initial states are drawn by the subclass from the env's ``torch.Generator``
    (seeded by ``set_seed``), or one per slot from its own seed:
    ``reset(td, seeds=...)`` takes one int per reset slot (in slot order) and
    draws each slot's state as a 1-slot env seeded with it would, whatever the
    other slots do (the population collector seeds every trajectory this way).
    To start slots from given states, as the tests do with states copied from
    gymnasium, pass float64 ``"qpos"`` ``[num_envs, nq]`` and ``"qvel"``
    ``[num_envs, nv]`` entries to ``reset`` with ``set_state=True``;
    only the slots selected by ``"_reset"`` (all by default) take them.
    :attr:`qpos` and :attr:`qvel` return the current state.

    Subclasses set the class constants and implement :meth:`_initial_state`,
    :meth:`_observation` and, where needed, :meth:`_terminal` and
    :meth:`_extras` (per-step ``[N, 1]`` quantities named in ``EXTRA_KEYS``,
    declared in the observation spec): vectorised over the slots. A subclass
    that runs code per slot instead (gymnasium's own step, in
    :class:`~torchrl_opc.envs.gymnasium_mujoco.GymnasiumMujocoEnv`) overrides
    :meth:`_load_model`, :meth:`_advance` and :meth:`_start`.

    Args:
        task: a key of ``TASK_REWARDS``, or ``None`` for the reward-free env
            (reward always 0).
        num_envs: number of simulations (the env's batch size).
        device: torch device of the returned tensors (simulation runs on CPU).
        num_threads: native threads stepping the simulations; defaults to the
            CPUs available to the process.

    Raises:
        ValueError: if ``task`` is unknown or ``num_envs`` is not positive.

    Examples:
        >>> from torchrl_opc.envs.hopper import HopperEnv
        >>> env = HopperEnv("forward", num_envs=4, num_threads=1)
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> env.qpos.shape, env.qvel.shape
        ((4, 6), (4, 6))
        >>> env.rollout(3)["next", "observation"].shape
        torch.Size([4, 3, 11])
    """

    ENV_NAME: ClassVar[str]
    XML_FILE: ClassVar[str]
    FRAME_SKIP: ClassVar[int]
    MAX_STEPS: ClassVar[int]
    OBSERVATION_LOW: ClassVar[tuple[float, ...]]
    OBSERVATION_HIGH: ClassVar[tuple[float, ...]]
    TASK_REWARDS: ClassVar[dict[str, RewardFn]]
    EXTRA_KEYS: ClassVar[tuple[str, ...]] = ()
    PERSISTENT: ClassVar[bool] = False

    batch_locked = True
    _supports_set_state = True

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
        self.model = self._load_model()
        self.dt = self.model.opt.timestep * self.FRAME_SKIP
        self.obs_dim = self._observation_dim()
        self.action_dim = self.model.nu
        if num_threads is None:
            num_threads = _default_num_threads()
        self.num_threads = max(1, min(num_threads, num_envs))
        self._sims = mujoco.batch.Batch(
            self.model, num_envs, nthread=self.num_threads, persistent=self.PERSISTENT
        )
        self._sims.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        # Live [N, nq] / [N, nv] / [N, nu] views of the simulations' state rows.
        self._qpos = self._sims.bind("qpos")
        self._qvel = self._sims.bind("qvel")
        self._ctrl = self._sims.bind("ctrl")
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._terminated = np.zeros(num_envs, dtype=bool)
        self._truncated = np.zeros(num_envs, dtype=bool)
        # The observation and extras of every slot, updated for the slots that move.
        self._obs = np.zeros((num_envs, self.obs_dim), dtype=np.float32)
        self._extra = {key: np.zeros(num_envs) for key in self.EXTRA_KEYS}
        self._generator = torch.Generator()
        self._set_seed(None)
        self._make_specs()

    # ----------------------------------------------------------------- subclass hooks
    def _load_model(self) -> mujoco.MjModel:
        """The model every slot simulates (by default gymnasium's ``XML_FILE``)."""
        return gymnasium_model(self.XML_FILE)

    def _observation_dim(self) -> int:
        """Length of the observation (by default that of ``OBSERVATION_LOW``)."""
        return len(self.OBSERVATION_LOW)

    @abc.abstractmethod
    def _initial_state(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Draw ``n`` gymnasium initial states ``(qpos [n, nq], qvel [n, nv])``, float64."""
        raise NotImplementedError

    def _observation(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Gymnasium's observation ``[N, obs_dim]`` (float64) of the states.

        Needed by the default :meth:`_advance` and :meth:`_start`; a subclass that
        observes otherwise overrides those instead.
        """
        raise NotImplementedError(f"{type(self).__name__} must implement _observation.")

    def _terminal(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Bool ``[N]``: whether each state ends its episode (never, by default)."""
        return np.zeros(qpos.shape[0], dtype=bool)

    def _extras(
        self, qpos_before: np.ndarray, qpos: np.ndarray, qvel: np.ndarray
    ) -> dict[str, np.ndarray]:
        """Per-step quantities ``[N]`` named in ``EXTRA_KEYS`` (zero state change gives 0)."""
        return {}

    def _advance(self, sel: slice | np.ndarray, action: np.ndarray) -> None:
        """Step the live slots ``sel`` with their actions ``[n, nu]``.

        Writes the clipped actions to ``ctrl``, advances the simulations by
        ``FRAME_SKIP`` substeps and updates the slots' observation, extras and
        ``terminated`` flag.
        """
        # MuJoCo clamps ctrl to ctrlrange ([-1, 1] in both models) exactly like this.
        self._ctrl[sel] = np.clip(action, -1.0, 1.0)
        qpos_before = self._qpos[sel].copy()
        self._sims.step(None if isinstance(sel, slice) else sel, nstep=self.FRAME_SKIP)
        qpos, qvel = self._refresh(sel, qpos_before)
        self._terminated[sel] = self._terminal(qpos, qvel)

    def _start(self, ids: np.ndarray) -> None:
        """Observation and extras of the slots ``ids``, just reset (extras of no motion)."""
        self._refresh(ids, self._qpos[ids])

    # ----------------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        shape, dev = self.batch_size, self.device
        flag = Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=dev)
        scalar = Unbounded(shape=(*shape, 1), dtype=torch.float32, device=dev)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*shape, self.obs_dim), dtype=torch.float32, device=dev),
            **{key: scalar.clone() for key in self.EXTRA_KEYS},
            shape=shape,
        )
        self.action_spec = Bounded(
            low=-1.0, high=1.0, shape=(*shape, self.action_dim), dtype=torch.float32, device=dev
        )
        self.reward_spec = scalar.clone()
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=shape
        )

    # ----------------------------------------------------------------------- state
    @property
    def qpos(self) -> np.ndarray:
        """The slots' float64 ``qpos`` ``[num_envs, nq]`` (a copy)."""
        return self._qpos.copy()

    @property
    def qvel(self) -> np.ndarray:
        """The slots' float64 ``qvel`` ``[num_envs, nv]`` (a copy)."""
        return self._qvel.copy()

    def _tensor(self, array: np.ndarray, dtype: type = np.float32) -> torch.Tensor:
        # A copy (the env's arrays change in place at every step), made by numpy:
        # torch's own copies of such small arrays go through its intra-op thread pool.
        return torch.from_numpy(np.array(array, dtype=dtype)).to(self.device)

    def _refresh(
        self, sel: slice | np.ndarray, qpos_before: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Recompute the cached observation and extras of the slots ``sel``; return their state."""
        qpos, qvel = self._qpos[sel], self._qvel[sel]
        self._obs[sel] = self._observation(qpos, qvel)
        for key, value in self._extras(qpos_before, qpos, qvel).items():
            self._extra[key][sel] = value
        return qpos, qvel

    def _output(self) -> TensorDict:
        """Observation, extra quantities and done flags of every slot (fresh tensors)."""
        out = {
            "observation": self._tensor(self._obs),
            "done": self._tensor((self._terminated | self._truncated)[:, None], bool),
            "terminated": self._tensor(self._terminated[:, None], bool),
            "truncated": self._tensor(self._truncated[:, None], bool),
        }
        for key in self.EXTRA_KEYS:
            out[key] = self._tensor(self._extra[key][:, None])
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    # --------------------------------------------------------------- reset / step
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        n = self.batch_size[0]
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is None:
            ids = np.arange(n)
        else:
            ids = np.flatnonzero(reset.reshape(n).cpu().numpy())
        if ids.size:
            if kwargs.get("set_state", False):
                if tensordict is None or not {"qpos", "qvel"} <= set(tensordict.keys()):
                    raise KeyError(
                        'reset(set_state=True) needs float64 "qpos" [N, nq] and "qvel" [N, nv].'
                    )
                qpos = tensordict["qpos"].cpu().to(torch.float64).numpy()[ids]
                qvel = tensordict["qvel"].cpu().to(torch.float64).numpy()[ids]
            elif kwargs.get("seeds") is not None:
                qpos, qvel = self._seeded_initial_states(check_seeds(kwargs["seeds"], ids.size))
            else:
                qpos, qvel = self._initial_state(ids.size)
            self._sims.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
            self._qpos[ids] = qpos
            self._qvel[ids] = qvel
            self._steps[ids] = 0
            self._terminated[ids] = False
            self._truncated[ids] = False
            self._start(ids)
        return self._output()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"]
        active = ~(self._terminated | self._truncated)
        partial = tensordict.get("_step", None)
        if partial is not None:
            active &= partial.reshape(-1).cpu().numpy()
        # Work on the live slots only: a slice when all are live, else their indices.
        everyone = bool(active.all())
        sel = slice(None) if everyone else np.flatnonzero(active)
        for extra in self._extra.values():
            extra[~active] = 0.0  # a slot that does not move has no velocity
        if everyone or sel.size:
            self._advance(sel, action.detach().cpu().numpy()[sel])
            self._steps[sel] += 1
            self._truncated[sel] = self._steps[sel] >= self.MAX_STEPS
        out = self._output()
        reward = self._tensor(np.zeros((self.batch_size[0], 1)))
        if self._reward_fn is not None and (everyone or sel.size):
            transition = TensorDict(
                {
                    "observation": tensordict["observation"],
                    "action": action,
                    "next": out.select("observation", "terminated", *self.EXTRA_KEYS),
                },
                batch_size=self.batch_size,
                device=self.device,
            )
            if everyone:
                reward = self._reward_fn(transition)
            else:
                index = torch.from_numpy(sel).to(self.device)
                reward[index] = self._reward_fn(transition[index])
        out["reward"] = reward
        return out

    def _seeded_initial_states(self, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One initial state per seed, each drawn as ``_initial_state(1)`` from that seed.

        The env's own generator is left as it was.
        """
        saved = self._generator.get_state()
        try:
            states = []
            for seed in seeds.tolist():
                self._generator.manual_seed(seed)
                states.append(self._initial_state(1))
        finally:
            self._generator.set_state(saved)
        return np.concatenate([q for q, _ in states]), np.concatenate([v for _, v in states])

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(seed)

    def _uniform(self, low: float, high: float, *shape: int) -> np.ndarray:
        """Float64 ``U(low, high)`` samples from the env's generator."""
        u = torch.rand(*shape, generator=self._generator, dtype=torch.float64)
        return (low + (high - low) * u).numpy()
