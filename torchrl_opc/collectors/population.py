"""Roll out a whole policy population in one batched env, chunk by chunk."""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import BaseCollector
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from torchrl_opc._checks import check_positive_int, check_seed
from torchrl_opc.data.trajectory_store import META_FILE, TrajectoryStore
from torchrl_opc.envs import check_env_name, check_task, make_env
from torchrl_opc.modules.policy import PolicyPopulation

__all__ = ["PolicyPopulationCollector", "rollout_population"]

DONE_KEYS = ("done", "terminated", "truncated")


def _population_digest(population: PolicyPopulation) -> str:
    """SHA-1 of the population's parameters: a resumed run must roll the same policies."""
    params = population.params.detach().to("cpu", torch.float32).contiguous()
    return hashlib.sha1(params.numpy().tobytes()).hexdigest()


def _chunk_seed(seed: int, chunk: int) -> int:
    """Seed of chunk ``chunk``: independent of how many chunks there are."""
    return int(np.random.SeedSequence([seed, chunk]).generate_state(1)[0])


def rollout_population(
    env: EnvBase,
    population: PolicyPopulation,
    max_steps: int,
    *,
    downsample: int = 1,
    keep_reward: bool = False,
) -> TensorDictBase:
    """Roll every slot of ``env`` once from a reset until all episodes have ended.

    Slots are policy-major: slot ``j`` is acted on by policy
    ``j // (env.batch_size[0] // len(population))``. A policy whose slots have all
    ended is no longer evaluated (Hopper episodes end at very different times).

    Args:
        env: a batched env whose done slots stay frozen until reset.
        population: the policies, ``len(population)`` dividing the env batch.
        max_steps: the env's episode limit (the padded length ``T``).
        downsample: keep every ``downsample``-th step (``t = 0, k, 2k, ...``).
        keep_reward: keep ``("next", "reward")`` (drop it for reward-free envs).

    Returns:
        ``[num_slots, ceil(T / downsample)]`` steps with a boolean ``"mask"`` of
        valid steps (zero-padded after the episode's end).
    """
    num_slots = env.batch_size[0]
    num_policies = len(population)
    if num_slots % num_policies:
        raise ValueError(
            f"the env's {num_slots} slots cannot be split evenly among {num_policies} policies."
        )
    per_policy = num_slots // num_policies
    action_spec = env.full_action_spec[env.action_key]
    td = env.reset()
    active = torch.arange(num_policies)
    acting = population
    slots = torch.arange(num_slots)  # the slots of the acting policies
    dropped = DONE_KEYS if keep_reward else (*DONE_KEYS, ("next", "reward"))
    steps, alive = [], torch.ones(num_slots, dtype=torch.bool)
    for t in range(max_steps):
        action = action_spec.zero()
        with torch.no_grad():
            obs = td["observation"][slots].view(len(active), per_policy, -1)
            action[slots] = acting.mean_action(obs).reshape(len(slots), -1).to(action.dtype)
        td.set(env.action_key, action)
        td = env.step(td)
        if t % downsample == 0:
            steps.append(td.exclude(*dropped).set("mask", alive.clone()))
        alive &= ~td["next", "done"].reshape(num_slots)
        if not alive.any():
            break
        still = alive.view(num_policies, per_policy).any(-1)
        if still.sum() * 2 <= len(active):  # re-gather the acting policies when half have ended
            active = still.nonzero().squeeze(-1)
            acting = population[active]
            slots = (active[:, None] * per_policy + torch.arange(per_policy)).reshape(-1)
        td = step_mdp(td, keep_other=False)
    data = torch.stack(steps, dim=1)
    data.masked_fill_(~data["mask"], 0)  # frozen steps after the end read as padding
    length = math.ceil(max_steps / downsample)
    if data.shape[1] < length:
        pad = data[:, :1].expand(num_slots, length - data.shape[1]).clone().zero_()
        data = torch.cat([data, pad], dim=1)
    return data


class PolicyPopulationCollector(BaseCollector):
    """Collects ``trajectories_per_policy`` full episodes of every policy of a population.

    All policies of a chunk act in one batched env (one slot per policy and
    trajectory, distinct seeded initial states), with deterministic (mean)
    actions as the paper rolls out (App. D). Each chunk is written to a
    :class:`~torchrl_opc.data.TrajectoryStore` as soon as it ends and committed
    atomically; rerunning an interrupted collection with the same arguments
    skips the committed chunks, so nothing is lost, duplicated or missing (the
    partial files of a chunk that was not committed are rewritten). One
    collector at a time writes a store: iterating holds an advisory lock on
    :attr:`storage_dir`, and a second collector there gets a ``RuntimeError``.
    The same seed gives bit-identical trajectories (each chunk's env is seeded
    from ``(seed, chunk index)`` only).

    Iterating the collector yields each newly collected chunk
    (``[policies_in_chunk * trajectories_per_policy, T]``);
    :meth:`collect` runs it to the end and returns the store.

    Args:
        env_name: ``"mountain_car"``, ``"reacher"`` or ``"hopper"``.
        population: the policies to roll out.

    Keyword Args:
        task: a task name (rewards are then stored too) or ``None`` (reward-free).
        trajectories_per_policy: episodes per policy.
        policies_per_chunk: policies rolled out together; defaults to a chunk of
            at most 8,192 env slots.
        storage_dir: directory of the store; a fresh temporary one if ``None``.
        downsample: temporal stride of the stored steps (1 keeps every step).
        seed: seed of the initial states, an int in ``[0, 2**63 - 1]``.
        progress: show a ``tqdm`` bar.

    Examples:
        >>> import torch
        >>> from torchrl_opc.collectors import PolicyPopulationCollector
        >>> from torchrl_opc.modules import PolicyPopulation, PolicySpec
        >>> pop = PolicyPopulation.uniform(
        ...     PolicySpec.for_env("reacher"), 10, generator=torch.Generator().manual_seed(0)
        ... )
        >>> collector = PolicyPopulationCollector(
        ...     "reacher", pop, trajectories_per_policy=2, policies_per_chunk=4, progress=False
        ... )
        >>> [chunk.batch_size for chunk in collector]
        [torch.Size([8, 50]), torch.Size([8, 50]), torch.Size([4, 50])]
        >>> collector.store.trajectories()["policy_id"][:, 0, 0].tolist()
        [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
    """

    trajs_per_batch = None
    replay_write_mode = None

    def __init__(
        self,
        env_name: str,
        population: PolicyPopulation,
        *,
        task: str | None = None,
        trajectories_per_policy: int = 1,
        policies_per_chunk: int | None = None,
        storage_dir: str | os.PathLike | None = None,
        downsample: int = 1,
        seed: int = 0,
        progress: bool = True,
    ) -> None:
        super().__init__()
        check_task(check_env_name(env_name), task)
        if not isinstance(population, PolicyPopulation):
            raise TypeError(
                f"population must be a PolicyPopulation, got {type(population).__name__}."
            )
        check_positive_int("trajectories_per_policy", trajectories_per_policy)
        check_positive_int("downsample", downsample)
        if policies_per_chunk is not None:
            check_positive_int("policies_per_chunk", policies_per_chunk)
        else:
            policies_per_chunk = max(1, 8192 // trajectories_per_policy)
        self.env_name = env_name
        self.task = task
        self.population = population
        self.trajectories_per_policy = trajectories_per_policy
        self.policies_per_chunk = min(policies_per_chunk, len(population))
        self.downsample = downsample
        self.seed = check_seed("seed", seed)
        self.progress = progress
        if storage_dir is None:
            storage_dir = tempfile.mkdtemp(prefix="opc_trajectories_")
        self.storage_dir = Path(storage_dir)
        if self.storage_dir.exists() and not self.storage_dir.is_dir():
            raise ValueError(
                f"storage_dir {str(self.storage_dir)!r} is a file, expected a directory "
                "(or a path that does not exist yet)."
            )
        self._store: TrajectoryStore | None = None

    @property
    def num_chunks(self) -> int:
        """Number of chunks the population is split into."""
        return math.ceil(len(self.population) / self.policies_per_chunk)

    def _expected_meta(self) -> dict[str, Any]:
        return {
            "env_name": self.env_name,
            "task": self.task,
            "num_policies": len(self.population),
            "num_params": self.population.policy_spec.num_params,
            "population_sha1": _population_digest(self.population),
            "trajectories_per_policy": self.trajectories_per_policy,
            "policies_per_chunk": self.policies_per_chunk,
            "num_chunks": self.num_chunks,
            "downsample": self.downsample,
            "seed": self.seed,
        }

    @property
    def store(self) -> TrajectoryStore:
        """The store in :attr:`storage_dir`, opened (and checked) or created on first use."""
        if self._store is None:
            if (self.storage_dir / META_FILE).is_file():
                self._store = self._open_store()
            else:
                fresh = TrajectoryStore(self.storage_dir, self._expected_meta())
                with fresh.writer_lock():  # another collector may have created it meanwhile
                    if (self.storage_dir / META_FILE).is_file():
                        self._store = self._open_store()
                    else:
                        fresh.save_meta()
                        self._store = fresh
        return self._store

    def _open_store(self) -> TrajectoryStore:
        """Open the existing store in :attr:`storage_dir`, checking it is this collection."""
        expected = self._expected_meta()
        store = TrajectoryStore.load(self.storage_dir)
        found = {key: store.meta.get(key) for key in expected}
        if found != expected:
            diff = {k: (found[k], v) for k, v in expected.items() if found[k] != v}
            raise ValueError(
                f"storage_dir {str(self.storage_dir)!r} holds a different collection; "
                f"(found, requested) per differing field: {diff}. Use another directory."
            )
        return store

    def collect_chunk(self, chunk: int) -> TensorDictBase:
        """Roll out the policies of chunk ``chunk`` (does not write them)."""
        first = chunk * self.policies_per_chunk
        policies = self.population[first : first + self.policies_per_chunk]
        n = self.trajectories_per_policy
        env = make_env(self.env_name, self.task, num_envs=len(policies) * n)
        env.set_seed(_chunk_seed(self.seed, chunk))
        max_steps = type(env).MAX_STEPS
        data = rollout_population(
            env, policies, max_steps, downsample=self.downsample, keep_reward=self.task is not None
        )
        ids = TensorDict(
            policy_id=torch.arange(first, first + len(policies), dtype=torch.int32)
            .repeat_interleave(n)
            .unsqueeze(-1),
            trajectory_id=torch.arange(n, dtype=torch.int32).repeat(len(policies)).unsqueeze(-1),
            batch_size=[data.shape[0], 1],
        )
        return data.update(ids.expand(data.shape).clone())

    def iterator(self) -> Iterator[TensorDictBase]:
        """Collect and store every chunk not yet committed, yielding each.

        Holds the store's writer lock throughout (released when the iteration
        ends or is abandoned). A complete store is only read: nothing is
        written, not even the lock file (it may sit on a read-only mount).
        What the store's readers get (:attr:`TrajectoryStore.buffer`,
        :meth:`TrajectoryStore.trajectories`) is mapped copy-on-write: editing
        it never changes the files.

        Raises:
            RuntimeError: if another collector is writing the same :attr:`storage_dir`.
        """
        if self.store.complete:
            return
        with self.store.writer_lock():
            self._store = None  # reread under the lock: another writer may have committed
            store = self.store
            try:
                yield from self._collect_missing(store)
            finally:
                store.close_writer()

    def _collect_missing(self, store: TrajectoryStore) -> Iterator[TensorDictBase]:
        todo = [c for c in range(self.num_chunks) if c not in store.meta["completed_chunks"]]
        n = self.trajectories_per_policy
        with tqdm(
            total=len(self.population),
            initial=len(self.population) - sum(self._chunk_size(c) for c in todo),
            desc=f"collecting {self.env_name}",
            unit="policy",
            disable=not self.progress,
        ) as bar:
            for chunk in todo:
                data = self.collect_chunk(chunk)
                store.write_chunk(chunk, chunk * self.policies_per_chunk * n, data)
                bar.update(self._chunk_size(chunk))
                bar.set_postfix(steps=int(data["mask"].sum()))
                yield data

    def __len__(self) -> int:
        """Number of chunks that iterating will collect (those not yet committed)."""
        return self.num_chunks - len(self.store.meta["completed_chunks"])

    def _chunk_size(self, chunk: int) -> int:
        first = chunk * self.policies_per_chunk
        return min(self.policies_per_chunk, len(self.population) - first)

    def collect(self) -> TrajectoryStore:
        """Run the collection to the end (resuming if interrupted) and return the store.

        The store's views are copy-on-write: editing them (or extending its
        buffer) changes memory only, never the files.
        """
        for _ in self:  # each chunk is written to the store as soon as it is collected
            continue
        return self.store

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Set the seed of the initial states (before collecting); returns it."""
        if self._store is not None:
            raise RuntimeError("set_seed must be called before the collection starts.")
        self.seed = check_seed("seed", seed)
        return self.seed

    def state_dict(self) -> OrderedDict:
        """The seed and the committed chunks."""
        return OrderedDict(
            seed=self.seed, completed_chunks=list(self.store.meta["completed_chunks"])
        )

    def load_state_dict(self, state_dict: OrderedDict) -> None:
        """Check that ``state_dict`` describes this collection (progress lives in the store)."""
        if state_dict["seed"] != self.seed:
            raise ValueError(f"state_dict seed {state_dict['seed']} != collector seed {self.seed}.")

    def shutdown(
        self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True
    ) -> None:
        """Nothing to release: each chunk's env lives only while it is collected."""
