"""The rollout engines of policy populations: whole populations, or trajectories in slots.

* :func:`rollout_population`: every policy of a population for one episode in
  one batched env (a generation of PGPE, the yardstick's episodes);
* :func:`collect_chunk`: ``trajectories_per_policy`` episodes of each policy of
  a chunk in a fixed number of env slots kept full (continuous batching), each
  trajectory's initial state seeded by :func:`trajectory_seed`; what
  :class:`~torchrl_opc.collectors.PolicyPopulationCollector` runs, in this
  process or in a Ray task.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

from torchrl_opc._checks import check_positive_int
from torchrl_opc._seeding import derive_seed
from torchrl_opc._threads import loop_threads
from torchrl_opc.data.trajectory_store import MASK_KEY, TRAJECTORY_KEY
from torchrl_opc.envs import make_env
from torchrl_opc.modules.policy import PolicyPopulation

__all__ = [
    "DONE_KEYS",
    "ContinuousRollout",
    "collect_chunk",
    "count_policies",
    "in_trajectory_order",
    "rollout_population",
    "trajectory_seed",
]

DONE_KEYS = ("done", "terminated", "truncated")


def _env_inputs(policy: TensorDictModuleBase, env: EnvBase) -> list:
    """The policy's ``in_keys`` the env observes (read once per rollout, not per step)."""
    observed = set(env.full_observation_spec.keys(True, True))
    return [key for key in policy.in_keys if key in observed]


def _act(
    policy: TensorDictModuleBase,
    in_keys: list,
    td: TensorDictBase,
    slots: torch.Tensor,
    policy_id: torch.Tensor,
) -> torch.Tensor:
    """``policy``'s actions for ``slots`` of the env's ``td``, as a TorchRL module is called.

    The input holds ``in_keys`` (:func:`_env_inputs`) at those slots and
    ``"policy_id"`` (each slot's policy); the actions are read from the policy's
    first ``out_keys`` entry.
    """
    acting = TensorDict({key: td[key][slots] for key in in_keys}, batch_size=[len(slots)])
    acting.set("policy_id", policy_id)
    with torch.no_grad():
        return policy(acting)[policy.out_keys[0]]


def count_policies(policy: object, num_policies: int | None) -> int:
    """How many policies ``policy`` holds: its length, its population's, or ``num_policies``."""
    if not isinstance(policy, TensorDictModuleBase):
        raise TypeError(
            "policy must be a PolicyPopulation or a TensorDictModule reading the env's "
            f'observation and "policy_id", got {type(policy).__name__}.'
        )
    held = policy if isinstance(policy, PolicyPopulation) else getattr(policy, "population", None)
    if num_policies is not None:
        check_positive_int("num_policies", num_policies)
        if isinstance(held, PolicyPopulation) and len(held) != num_policies:
            raise ValueError(
                f"num_policies={num_policies}, but the policy holds {len(held)} policies."
            )
        return num_policies
    if not isinstance(held, PolicyPopulation):
        raise ValueError(
            f"num_policies is needed for a {type(policy).__name__} (it holds no "
            "PolicyPopulation to count): how many policies its policy_id selects among."
        )
    return len(held)


@loop_threads()
def rollout_population(
    env: EnvBase,
    population: TensorDictModuleBase,
    max_steps: int,
    *,
    num_policies: int | None = None,
    downsample: int = 1,
    keep_reward: bool = False,
) -> TensorDictBase:
    """Roll every slot of ``env`` once from a reset until all episodes have ended.

    Slots are policy-major: slot ``j`` is acted on by policy
    ``j // (env.batch_size[0] // num_policies)``. The policy is called as a
    TorchRL module, ``population(td)``, on the acting slots' entries of its
    ``in_keys`` and their ``"policy_id"``, its action read from its first
    ``out_keys`` entry; a policy whose slots have all ended is no longer
    evaluated (Hopper episodes end at very different times). Runs on one torch
    thread, the caller's count restored after.

    Args:
        env: a batched env whose done slots stay frozen until reset.
        population: the policies: a :class:`PolicyPopulation`, a module holding
            one as ``.population`` (a :class:`~torchrl_opc.modules.LatentDecoderActor`),
            or any TensorDictModule reading the env's observation and
            ``"policy_id"`` (give ``num_policies`` then).
        max_steps: the env's episode limit (the padded length ``T``).
        num_policies: the number of policies (dividing the env batch); read
            from the population if ``None``.
        downsample: keep every ``downsample``-th step (``t = 0, k, 2k, ...``).
        keep_reward: keep ``("next", "reward")`` (drop it for reward-free envs).

    Returns:
        ``[num_slots, ceil(T / downsample)]`` steps with TorchRL's boolean
        ``("collector", "mask")`` of valid steps (zero-padded after the episode's end).
    """
    num_slots = env.batch_size[0]
    num_policies = count_policies(population, num_policies)
    if num_slots % num_policies:
        raise ValueError(
            f"the env's {num_slots} slots cannot be split evenly among {num_policies} policies."
        )
    per_policy = num_slots // num_policies
    action_spec = env.full_action_spec[env.action_key]
    td = env.reset()
    in_keys = _env_inputs(population, env)
    active = torch.arange(num_policies)
    slots = torch.arange(num_slots)  # the slots of the acting policies
    dropped = DONE_KEYS if keep_reward else (*DONE_KEYS, ("next", "reward"))
    steps, alive = [], torch.ones(num_slots, dtype=torch.bool)
    for t in range(max_steps):
        action = action_spec.zero()
        action[slots] = _act(population, in_keys, td, slots, slots // per_policy).to(action.dtype)
        td.set(env.action_key, action)
        td = env.step(td)
        if t % downsample == 0:
            steps.append(td.exclude(*dropped).set(MASK_KEY, alive.clone()))
        alive &= ~td["next", "done"].reshape(num_slots)
        if not alive.any():
            break
        still = alive.view(num_policies, per_policy).any(-1)
        if still.sum() * 2 <= len(active):  # re-gather the acting policies when half have ended
            active = still.nonzero().squeeze(-1)
            slots = (active[:, None] * per_policy + torch.arange(per_policy)).reshape(-1)
        td = step_mdp(td, keep_other=False)
    data = torch.stack(steps, dim=1)
    data.masked_fill_(~data[MASK_KEY], 0)  # frozen steps after the end read as padding
    length = math.ceil(max_steps / downsample)
    if data.shape[1] < length:
        pad = data[:, :1].expand(num_slots, length - data.shape[1]).clone().zero_()
        data = torch.cat([data, pad], dim=1)
    return data


def trajectory_seed(seed: int, policy_id: int, trajectory: int) -> int:
    """Seed of the initial state of trajectory ``trajectory`` of policy ``policy_id``.

    Determined by the three ints alone, so a collection's trajectories do not
    depend on its chunks, slots, workers or order of completion.
    """
    return derive_seed(seed, policy_id, trajectory)


class ContinuousRollout:
    """Keeps a batched env full: a slot whose episode ends starts the next pending trajectory.

    Trajectory ``i`` is policy ``i // n``'s ``(i % n)``-th episode, started from
    the initial state seeded by :func:`trajectory_seed`; every valid step
    (every ``downsample``-th of each episode) is recorded with its trajectory's
    index. It builds its own env of ``min(num_slots, len(trajectories))``
    slots; rewards are recorded when ``task`` is given. Policies are called as
    TorchRL modules, ``policy(td)``, on a TensorDict of the acting slots'
    entries of their ``in_keys`` and ``"policy_id"`` (``i // n - first_policy``:
    the population may hold a chunk's policies only), the actions read from
    their first ``out_keys`` entry.
    """

    def __init__(
        self,
        env_name: str,
        task: str | None,
        policy: TensorDictModuleBase,
        trajectories: torch.Tensor,
        *,
        num_slots: int,
        trajectories_per_policy: int,
        seed: int,
        downsample: int,
        first_policy: int = 0,
        num_threads: int | None = None,
    ) -> None:
        num_slots = min(num_slots, len(trajectories))
        self.env = make_env(env_name, task, num_envs=num_slots, num_threads=num_threads)
        self.policy, self.first_policy = policy, first_policy
        self.todo = trajectories.tolist()  # pending trajectory indices, in order
        self.next = 0
        self.n, self.seed, self.downsample = trajectories_per_policy, seed, downsample
        self.dropped = DONE_KEYS if task is not None else (*DONE_KEYS, ("next", "reward"))
        self.slot_trajectory = torch.full((num_slots,), -1, dtype=torch.int64)
        self.slot_step = torch.zeros(num_slots, dtype=torch.int64)
        self.acting = torch.arange(num_slots)  # the slots the policy is evaluated on
        self.td = self._start(torch.ones(num_slots, dtype=torch.bool), None)
        self.in_keys = _env_inputs(policy, self.env)

    def _start(self, free: torch.Tensor, td: TensorDictBase | None) -> TensorDictBase | None:
        """Start pending trajectories in the ``free`` slots (as many as are pending)."""
        slots = free.nonzero().squeeze(-1)[: len(self.todo) - self.next]
        if not len(slots):
            return td
        new = torch.tensor(self.todo[self.next : self.next + len(slots)], dtype=torch.int64)
        self.next += len(slots)
        seeds = [trajectory_seed(self.seed, i // self.n, i % self.n) for i in new.tolist()]
        self.slot_trajectory[slots] = new
        self.slot_step[slots] = 0
        if td is None:  # the first reset, of every slot
            return self.env.reset(seeds=seeds)
        reset = torch.zeros_like(free)
        reset[slots] = True
        request = td.select(*DONE_KEYS).set("_reset", reset.unsqueeze(-1))
        td[slots] = self.env.reset(request, seeds=seeds)[slots].exclude("_reset")
        return td

    def busy_below(self, stop: int) -> bool:
        """Whether a trajectory ``< stop`` is still running or waiting to start."""
        running = (self.slot_trajectory >= 0) & (self.slot_trajectory < stop)
        return (self.next < len(self.todo) and self.todo[self.next] < stop) or bool(running.any())

    def step(self) -> TensorDictBase:
        """One env step of every live slot; returns the recorded steps (flat)."""
        live = self.slot_trajectory >= 0
        if self.next == len(self.todo) and live.sum() * 2 <= len(self.acting):
            self.acting = live.nonzero().squeeze(-1)  # nothing left to start: shrink
        td = self.td
        trajectory = self.slot_trajectory[self.acting]
        # a slot that has ended acts for policy 0 until the acting set shrinks
        policy_id = torch.where(trajectory >= 0, trajectory // self.n - self.first_policy, 0)
        action = self.env.full_action_spec[self.env.action_key].zero()
        action[self.acting] = _act(self.policy, self.in_keys, td, self.acting, policy_id).to(
            action.dtype
        )
        td.set(self.env.action_key, action)
        td = self.env.step(td)
        kept = live & (self.slot_step % self.downsample == 0)
        record = td.exclude(*self.dropped)[kept]
        record.set(TRAJECTORY_KEY, self.slot_trajectory[kept])
        ended = live & td["next", "done"].reshape(-1)
        self.slot_step += live
        self.slot_trajectory[ended] = -1
        self.td = self._start(ended, step_mdp(td, keep_other=False))
        return record


def in_trajectory_order(steps: TensorDictBase) -> TensorDictBase:
    """Recorded steps (step after step) reordered trajectory after trajectory."""
    return steps[torch.sort(steps.get(TRAJECTORY_KEY), stable=True).indices]


def collect_chunk(
    env_name: str,
    population: TensorDictModuleBase,
    *,
    task: str | None = None,
    first_policy: int = 0,
    num_policies: int | None = None,
    trajectories_per_policy: int = 1,
    num_slots: int = 8192,
    downsample: int = 1,
    seed: int = 0,
    num_threads: int | None = None,
) -> TensorDictBase:
    """Every trajectory of the policies ``first_policy, ..., first_policy + num_policies - 1``.

    What one chunk of :class:`PolicyPopulationCollector` holds, collected on
    its own by continuous batching in a fresh env (what a Ray task of the
    collector runs); bit-identical to the same policies' steps collected with
    the rest of the population.

    Args:
        env_name: ``"mountain_car"``, ``"reacher"`` or ``"hopper"``.
        population: a :class:`PolicyPopulation` of the chunk's policies only
            (policy ``first_policy + i`` is row ``i``), or another policy
            module, which is given the population-wide ``"policy_id"``.

    Keyword Args:
        task: a task name (rewards are then recorded) or ``None``.
        first_policy: the population index of the chunk's first policy.
        num_policies: the chunk's policies (default: ``len(population)`` of a
            ``PolicyPopulation``; needed for another module).
        trajectories_per_policy: episodes per policy.
        num_slots: env slots at most.
        downsample: temporal stride of the recorded steps.
        seed: the collection's seed.
        num_threads: native threads of a MuJoCo env (default: the CPUs available).

    Returns:
        The valid steps, trajectory after trajectory, with ``("collector", "traj_ids")``.
    """
    chunk = isinstance(population, PolicyPopulation)
    if num_policies is None:
        if not chunk:
            raise ValueError(f"num_policies is needed for a {type(population).__name__}.")
        num_policies = len(population)
    n = trajectories_per_policy
    todo = torch.arange(first_policy * n, (first_policy + num_policies) * n)
    rollout = ContinuousRollout(
        env_name,
        task,
        population,
        todo,
        num_slots=num_slots,
        trajectories_per_policy=n,
        seed=seed,
        downsample=downsample,
        first_policy=first_policy if chunk else 0,
        num_threads=num_threads,
    )
    steps = []
    with loop_threads():
        while rollout.busy_below(int(todo[-1]) + 1):
            steps.append(rollout.step())
    return in_trajectory_order(torch.cat(steps))
