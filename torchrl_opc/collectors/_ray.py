"""The Ray backend of the population collector: a farm of stateless chunk tasks.

Each Ray task collects one chunk (:func:`~torchrl_opc.collectors.collect_chunk`)
in its own process and returns its steps; the driver, the only process that
writes the store and its ``meta.json``, commits them in chunk order. Ray
retries a task whose worker dies (``max_retries``); an interrupted driver
resumes from the store like the local backend, since every trajectory is
seeded by its own ids. TorchRL's ``RayCollector`` distributes frame-budget
collectors, not this population-sized work, hence a farm of our own.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_opc._checks import check_positive_int

RAY_OPTIONS = ("ray_init_config", "remote_config", "max_inflight", "max_retries")


def import_ray() -> Any:
    """Ray, imported on first use (it is the optional ``[ray]`` extra)."""
    try:
        return importlib.import_module("ray")
    except ImportError as error:
        raise ImportError(
            'backend="ray" needs Ray: pip install "torchrl_opc[ray]" (or pip install ray).'
        ) from error


def check_ray_options(options: dict[str, Any] | None) -> dict[str, Any]:
    """The Ray backend's options, checked, with their defaults.

    * ``ray_init_config``: keyword arguments of ``ray.init`` when no Ray is
      running in this process (e.g. ``{"address": "auto"}`` to join a cluster
      started with ``ray start``); a local Ray started here is shut down at the end.
    * ``remote_config``: resources of each chunk task (default ``{"num_cpus": 1}``);
      a MuJoCo env in a task steps on as many native threads as it has CPUs.
    * ``max_inflight``: tasks submitted and not yet committed, at most
      (default: the cluster's CPUs divided by the CPUs of a task).
    * ``max_retries``: retries of a task whose worker died (default 3).
    """
    options = dict(options or {})
    unknown = set(options) - set(RAY_OPTIONS)
    if unknown:
        raise ValueError(
            f"backend_options has unknown keys {sorted(unknown)}; expected some of "
            f"{list(RAY_OPTIONS)}."
        )
    for name in ("ray_init_config", "remote_config"):
        if not isinstance(options.get(name, {}), dict):
            raise TypeError(
                f"backend_options[{name!r}] must be a dict, got {type(options[name]).__name__}."
            )
    options.setdefault("ray_init_config", {})
    options["remote_config"] = {"num_cpus": 1, **options.get("remote_config", {})}
    if options.get("max_inflight") is not None:
        check_positive_int("backend_options['max_inflight']", options["max_inflight"])
    options.setdefault("max_inflight", None)
    max_retries = options.setdefault("max_retries", 3)
    if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
        raise ValueError(
            f"backend_options['max_retries'] must be an int >= 0, got {max_retries!r}."
        )
    return options


def _collect_chunk_task(
    env_name: str, policy: Any, kwargs: dict[str, Any], num_cpus: float
) -> dict[str, Any]:
    """A Ray task: one chunk's steps, as plain tensors (``TensorDict.to_dict``).

    ``policy`` is the chunk's ``(spec, params)`` for a population (only its
    rows travel), or the policy module itself.
    """
    from torchrl_opc.collectors.rollouts import collect_chunk
    from torchrl_opc.modules.policy import PolicyPopulation

    threads = max(1, int(num_cpus))
    torch.set_num_threads(threads)
    if isinstance(policy, tuple):
        policy = PolicyPopulation(*policy)
    return collect_chunk(env_name, policy, num_threads=threads, **kwargs).to_dict()


def run_in_order(
    function: Callable[..., Any], arguments: Iterable[tuple], options: dict[str, Any]
) -> Iterator[Any]:
    """``function(*args, num_cpus)`` for each ``args`` as stateless Ray tasks; results in order.

    At most ``max_inflight`` tasks are submitted and not yet yielded; on exit
    (the caller failed or stopped, the driver is interrupted) the tasks still
    running are cancelled, and a Ray started here is shut down.

    Args:
        function: a module-level function (what each task runs); it receives
            the CPUs of its task last.
        arguments: the tasks' positional arguments, in the order of the results.
        options: checked by :func:`check_ray_options`.
    """
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        ray.init(**options["ray_init_config"])
    inflight: dict[Any, int] = {}  # task -> its position
    try:
        remote_config = options["remote_config"]
        num_cpus = remote_config.get("num_cpus", 1)
        task = ray.remote(max_retries=options["max_retries"], **remote_config)(function)
        max_inflight = options["max_inflight"] or max(
            1, int(ray.cluster_resources().get("CPU", 1) // max(num_cpus, 1e-9))
        )
        todo, done = enumerate(arguments), {}
        position, submitted = 0, 0
        while True:
            # Submit while fewer than max_inflight tasks are running or waiting to be yielded.
            while len(inflight) + len(done) < max_inflight:
                item = next(todo, None)
                if item is None:
                    break
                inflight[task.remote(*item[1], num_cpus)] = item[0]
                submitted += 1
            if position == submitted:
                return
            while position not in done:
                ready, _ = ray.wait(list(inflight), num_returns=1)
                for ref in ready:
                    done[inflight.pop(ref)] = ray.get(ref)
            yield done.pop(position)
            position += 1
    finally:
        for ref in inflight:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


def ray_chunks(
    collector: Any, chunks: range, options: dict[str, Any]
) -> Iterator[tuple[int, TensorDictBase]]:
    """Collect ``chunks`` of ``collector`` as Ray tasks; yield ``(chunk, steps)`` in order."""
    from torchrl_opc.modules.policy import PolicyPopulation

    per_chunk, policy = collector.policies_per_chunk, collector.population
    kwargs = {
        "task": collector.task,
        "trajectories_per_policy": collector.trajectories_per_policy,
        "num_slots": collector.num_slots,
        "downsample": collector.downsample,
        "seed": collector.seed,
    }

    def task_arguments(chunk: int) -> tuple:
        first = chunk * per_chunk
        size = min(per_chunk, collector.num_policies - first)
        if isinstance(policy, PolicyPopulation):  # the chunk's rows only
            rows = policy.params[first : first + size].detach().cpu()
            policy_arg = (policy.policy_spec, rows)
        else:
            policy_arg = policy
        chunk_kwargs = {**kwargs, "first_policy": first, "num_policies": size}
        return collector.env_name, policy_arg, chunk_kwargs

    arguments = (task_arguments(c) for c in chunks)
    for chunk, steps in zip(
        chunks, run_in_order(_collect_chunk_task, arguments, options), strict=True
    ):
        yield chunk, TensorDict.from_dict(steps, batch_dims=1)
