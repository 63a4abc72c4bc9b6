"""A TorchRL collector of a policy population's trajectories into a trajectory store."""

from __future__ import annotations

import math
import os
import tempfile
from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import BaseCollector

from torchrl_opc._checks import (
    check_bool,
    check_memory_request,
    check_positive_int,
    check_seed,
    non_finite_rows,
)
from torchrl_opc._fingerprints import describe_differences, differences
from torchrl_opc._io import module_digest, tensor_digest
from torchrl_opc._progress import progress_bar
from torchrl_opc._threads import loop_threads
from torchrl_opc.collectors._contract import record_batch, update_local_policy
from torchrl_opc.collectors._ray import check_ray_options, ray_chunks
from torchrl_opc.collectors.rollouts import ContinuousRollout, count_policies, in_trajectory_order
from torchrl_opc.data.trajectory_store import META_FILE, TRAJECTORY_KEY, TrajectoryStore
from torchrl_opc.envs import ENV_CLASSES, check_env_name, check_task
from torchrl_opc.modules.policy import PolicyPopulation

__all__ = ["PolicyPopulationCollector"]

DEFAULT_SLOTS = 8192
BACKENDS = ("local", "ray")


def _population_digest(policy: TensorDictModuleBase) -> str:
    """SHA-1 of the policies: a resumed run must roll the same ones.

    A :class:`PolicyPopulation`'s float32 parameters; another module's class
    and ``state_dict`` (names and bytes).
    """
    if isinstance(policy, PolicyPopulation):
        return tensor_digest(policy.params.to(torch.float32), "sha1")
    return module_digest(policy, "sha1", prefix=type(policy).__qualname__, layout=False)


class PolicyPopulationCollector(BaseCollector):
    """Collects ``trajectories_per_policy`` full episodes of every policy of a population.

    The policies act in one batched env of ``num_slots`` slots kept full by
    continuous batching: when a slot's episode ends, the next pending
    (policy, trajectory) starts in it, until the population is exhausted; a
    policy is only evaluated on the slots it acts in. Actions are
    deterministic (the mean) as the paper rolls out (App. D), computed by
    calling the population as a TorchRL module on each step's acting slots
    (their ``"observation"`` and ``"policy_id"``). Each trajectory starts from
    an initial state seeded from ``(seed, policy id, trajectory index)``
    alone, so the stored trajectories are bit-identical whatever the chunk
    size, the number of slots or the order in which episodes end (for
    deterministic policies), on one machine: the population acts with a
    product whose rows do not depend on the batch
    (:meth:`~torchrl_opc.modules.PolicyPopulation.mean_action` with
    ``rowwise=True``); across CPUs the last bits may differ (README,
    "Development"). The stepping runs on one torch thread (the
    caller's thread count is restored between chunks; see
    :mod:`torchrl_opc._threads`); MuJoCo's native threads are the env's own.

    Only valid steps are stored, flat, in a
    :class:`~torchrl_opc.data.TrajectoryStore`; a chunk of
    ``policies_per_chunk`` policies is committed atomically as soon as all its
    trajectories have ended (chunks in order). Rerunning an interrupted
    collection with the same arguments skips the committed chunks, so nothing
    is lost, duplicated or missing. One collector at a time writes a store:
    iterating holds an advisory lock on :attr:`storage_dir`, and a second
    collector there gets a ``RuntimeError``.

    Iterating the collector yields each newly committed chunk's steps, flat
    (``[num_steps]``, with ``("collector", "traj_ids")``); :meth:`collect` runs
    it to the end and returns the store.

    Args:
        env_name: ``"mountain_car"``, ``"reacher"`` or ``"hopper"``.
        population: the policies to roll out: a :class:`PolicyPopulation`, or
            any TensorDictModule that reads ``"observation"`` and the int64
            ``"policy_id"`` of each slot and writes ``"action"`` (a stochastic
            actor, a user's own); give ``num_policies`` for one that holds no
            ``PolicyPopulation``.

    Keyword Args:
        num_policies: how many policies ``population`` selects among (read from
            a ``PolicyPopulation``, or a module's ``.population``, if ``None``).
        task: a task name (rewards are then stored too) or ``None`` (reward-free).
        trajectories_per_policy: episodes per policy.
        policies_per_chunk: policies per committed chunk; defaults to chunks of
            at most 8,192 trajectories.
        num_slots: env slots stepped together (default: 8,192, or fewer if the
            population has fewer trajectories).
        storage_dir: directory of the store; if ``None``, a fresh one in the
            system's temporary directory, removed once neither the collector
            nor its store is referenced any more (or at exit).
        downsample: temporal stride of the stored steps (1 keeps every step).
        seed: seed of the initial states, an int in ``[0, 2**63 - 1]``.
        progress: show a ``tqdm`` bar (on a terminal; else a plain progress line every
            30 s).
        backend: ``"local"`` (this process) or ``"ray"``: every chunk is a
            stateless Ray task on a local Ray or a cluster, the driver (this
            process) the only writer of the store; the store is bit-identical
            to the local one.
        backend_options: options of the Ray backend (see
            :func:`torchrl_opc.collectors._ray.check_ray_options`):
            ``ray_init_config`` (``ray.init`` arguments, e.g.
            ``{"address": "auto"}``), ``remote_config`` (each task's resources,
            default ``{"num_cpus": 1}``), ``max_inflight``, ``max_retries``.
        verify: verify the store :meth:`collect` returns (reads all its data,
            once per process and state of its files).

    Examples:
        >>> import torch
        >>> from torchrl_opc.collectors import PolicyPopulationCollector
        >>> from torchrl_opc.modules import PolicyPopulation, PolicySpec
        >>> pop = PolicyPopulation.uniform(
        ...     PolicySpec.for_env("hopper"), 10, generator=torch.Generator().manual_seed(0)
        ... )
        >>> collector = PolicyPopulationCollector(
        ...     "hopper", pop, trajectories_per_policy=2, policies_per_chunk=4, num_slots=3,
        ...     progress=False,
        ... )
        >>> [chunk["collector", "traj_ids"].unique().tolist() for chunk in collector][-1]
        [16, 17, 18, 19]
        >>> store = collector.store
        >>> store.trajectories()["policy_id"][:, 0, 0].tolist()
        [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
        >>> store.num_steps == int(store.trajectory_lengths().sum())
        True
    """

    def __init__(
        self,
        env_name: str,
        population: TensorDictModuleBase,
        *,
        num_policies: int | None = None,
        task: str | None = None,
        trajectories_per_policy: int = 1,
        policies_per_chunk: int | None = None,
        num_slots: int | None = None,
        storage_dir: str | os.PathLike | None = None,
        downsample: int = 1,
        seed: int = 0,
        progress: bool = True,
        backend: str = "local",
        backend_options: dict[str, Any] | None = None,
        verify: bool = True,
    ) -> None:
        super().__init__()
        self.verify = check_bool("verify", verify)
        check_task(check_env_name(env_name), task)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}.")
        if backend == "local" and backend_options:
            raise ValueError(
                f'backend_options are options of backend="ray"; got {backend_options!r} '
                'with backend="local".'
            )
        self.backend = backend
        self.backend_options = check_ray_options(backend_options) if backend == "ray" else {}
        self.num_policies = count_policies(population, num_policies)
        bad = non_finite_rows(population.params) if isinstance(population, PolicyPopulation) else []
        if len(bad):
            raise ValueError(
                f"population: the policies {bad[:8].tolist()} have NaN or infinite parameters, "
                "so their actions would be NaN: drop or fix them."
            )
        check_positive_int("trajectories_per_policy", trajectories_per_policy)
        check_positive_int("downsample", downsample)
        if policies_per_chunk is not None:
            check_positive_int("policies_per_chunk", policies_per_chunk)
        else:
            policies_per_chunk = max(1, DEFAULT_SLOTS // trajectories_per_policy)
        if num_slots is not None:
            check_positive_int("num_slots", num_slots)
        self.env_name = env_name
        self.task = task
        self.population = population
        self.total_frames = -1  # TorchRL's contract: it ends with the store, not by frames
        self._frames, self._iter = 0, -1  # what TorchRL's stats() reports: frames, batches - 1
        self.trajectories_per_policy = trajectories_per_policy
        check_memory_request(
            "trajectories_per_policy",
            trajectories_per_policy,
            8 * self.num_policies * trajectories_per_policy,
            "the trajectories' indices (int64, one per trajectory)",
        )
        self.policies_per_chunk = min(policies_per_chunk, self.num_policies)
        self.num_slots = min(
            num_slots or DEFAULT_SLOTS, self.num_policies * trajectories_per_policy
        )
        self.downsample = downsample
        self.seed = check_seed("seed", seed)
        self.progress = progress
        # A directory of our own, removed once neither we nor the store refer to it.
        self._temporary = (
            tempfile.TemporaryDirectory(prefix="opc_trajectories_") if storage_dir is None else None
        )
        self.storage_dir = Path(storage_dir if self._temporary is None else self._temporary.name)
        if self.storage_dir.exists() and not self.storage_dir.is_dir():
            raise ValueError(
                f"storage_dir {str(self.storage_dir)!r} is a file, expected a directory "
                "(or a path that does not exist yet)."
            )
        self._store: TrajectoryStore | None = None

    @property
    def num_chunks(self) -> int:
        """Number of chunks the population is split into."""
        return math.ceil(self.num_policies / self.policies_per_chunk)

    def expected_meta(self) -> dict[str, Any]:
        """The layout and provenance fields this collection's store records in ``meta.json``."""
        return {
            "env_name": self.env_name,
            "task": self.task,
            "num_policies": self.num_policies,
            "num_params": (
                self.population.policy_spec.num_params
                if isinstance(self.population, PolicyPopulation)
                else sum(p.numel() for p in self.population.parameters())
            ),
            "population_sha1": _population_digest(self.population),
            "trajectories_per_policy": self.trajectories_per_policy,
            "policies_per_chunk": self.policies_per_chunk,
            "num_chunks": self.num_chunks,
            "downsample": self.downsample,
            "max_steps": math.ceil(ENV_CLASSES[self.env_name].MAX_STEPS / self.downsample),
            "seed": self.seed,
        }

    @property
    def store(self) -> TrajectoryStore:
        """The store in :attr:`storage_dir`, opened (and checked) or created on first use."""
        if self._store is None:
            if (self.storage_dir / META_FILE).is_file():
                self._store = self._open_store()
            else:
                fresh = TrajectoryStore(self.storage_dir, self.expected_meta())
                with fresh.writer_lock():  # another collector may have created it meanwhile
                    if (self.storage_dir / META_FILE).is_file():
                        self._store = self._open_store()
                    else:
                        fresh.save_meta()
                        self._store = fresh
            self._store.temporary_directory = self._temporary
        return self._store

    def _open_store(self) -> TrajectoryStore:
        """Open the existing store in :attr:`storage_dir`, checking it is this collection.

        A store left incomplete has its committed chunks verified (once per process)
        before the collection resumes on top of them.
        """
        expected = self.expected_meta()
        store = TrajectoryStore.load(self.storage_dir)
        found = {key: store.meta.get(key) for key in expected}
        if found != expected:
            raise ValueError(
                f"storage_dir {str(self.storage_dir)!r} holds a different collection "
                f"({describe_differences(differences(found, expected))}). Use another directory."
            )
        if 0 < store.num_complete_chunks < store.meta["num_chunks"]:
            store.verify(once=True)  # resuming: what was committed must still be sound
        return store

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
            yield from self._collect_missing(self.store)

    def _collect_missing(self, store: TrajectoryStore) -> Iterator[TensorDictBase]:
        first = store.num_complete_chunks
        with progress_bar(
            f"collecting {self.env_name}",
            self.num_policies,
            unit="policies",
            initial=min(first * self.policies_per_chunk, self.num_policies),
            enabled=self.progress,
        ) as bar:
            if self.backend == "ray":
                chunks = ray_chunks(self, range(first, self.num_chunks), self.backend_options)
            else:
                chunks = self._local_chunks(first)
            for chunk, data in chunks:
                store.write_chunk(chunk, data)
                bar.update(self._chunk_size(chunk))
                bar.set_postfix(steps=len(data))
                trajectories = self._chunk_size(chunk) * self.trajectories_per_policy
                record_batch(self, len(data), trajectories)
                yield data

    def _local_chunks(self, first: int) -> Iterator[tuple[int, TensorDictBase]]:
        """Chunks ``first, ...`` by continuous batching in one env kept full across chunks."""
        n = self.trajectories_per_policy
        start = first * self.policies_per_chunk * n
        todo = torch.arange(start, self.num_policies * n)
        rollout = ContinuousRollout(
            self.env_name,
            self.task,
            self.population,
            todo,
            num_slots=self.num_slots,
            trajectories_per_policy=n,
            seed=self.seed,
            downsample=self.downsample,
        )
        pending: list[TensorDictBase] = []
        for chunk in range(first, self.num_chunks):
            stop = min((chunk + 1) * self.policies_per_chunk, self.num_policies) * n
            with loop_threads():  # not around the yield: the caller keeps its threads
                while rollout.busy_below(stop):
                    pending.append(rollout.step())
            steps = torch.cat(pending)
            ours = steps.get(TRAJECTORY_KEY) < stop
            pending = [steps[~ours]]
            yield chunk, in_trajectory_order(steps[ours])

    def __len__(self) -> int:
        """Number of chunks that iterating will collect (those not yet committed).

        Reads the store if there is one and writes nothing: without a store, every chunk.
        """
        if self._store is None and not (self.storage_dir / META_FILE).is_file():
            return self.num_chunks
        return self.num_chunks - self.store.num_complete_chunks

    def _chunk_size(self, chunk: int) -> int:
        first = chunk * self.policies_per_chunk
        return min(self.policies_per_chunk, self.num_policies - first)

    def collect(self) -> TrajectoryStore:
        """Run the collection to the end (resuming if interrupted) and return the store.

        With ``verify`` (the default), the store is verified before it is
        returned (:meth:`~torchrl_opc.data.TrajectoryStore.verify` with
        ``once=True``: every chunk's checksums, once per process and state of
        its files), so a finished store that was damaged since is refused, not
        served. The store's views are copy-on-write: editing them (or extending
        its buffer) changes memory only, never the files.

        Raises:
            ValueError: naming the file, if the store is damaged.
        """
        for _ in self:  # each chunk is written to the store as soon as it is collected
            continue
        if self.verify:
            self.store.verify(once=True)
        return self.store

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Set the seed of the initial states (before collecting); returns it.

        Raises:
            ValueError: with ``static_seed``: every trajectory's initial state
                is seeded by its own ``(seed, policy, trajectory)``, so no two
                share one (the store's promise).
        """
        if static_seed:
            raise ValueError(
                "static_seed=True is not supported: each trajectory's initial state is seeded "
                "by (seed, policy, trajectory), none is reused."
            )
        if self._store is not None:
            raise RuntimeError("set_seed must be called before the collection starts.")
        self.seed = check_seed("seed", seed)
        return self.seed

    def _maybe_fallback_update(self, policy_or_weights=None, *, model_id=None) -> None:
        """``update_policy_weights_``: the population acts in this process."""
        update_local_policy(self.population, policy_or_weights)

    def state_dict(self) -> OrderedDict:
        """The seed and the number of committed chunks."""
        return OrderedDict(seed=self.seed, completed_chunks=self.store.num_complete_chunks)

    def load_state_dict(self, state_dict: OrderedDict) -> None:
        """Check that ``state_dict`` describes this collection (progress lives in the store)."""
        if state_dict["seed"] != self.seed:
            raise ValueError(f"state_dict seed {state_dict['seed']} != collector seed {self.seed}.")

    def shutdown(
        self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True
    ) -> None:
        """Nothing to release: each chunk's env lives only while it is collected."""
