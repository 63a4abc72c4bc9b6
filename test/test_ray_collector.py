"""The Ray backend of the population collector: the same store as the local one, faults survived."""

import os
import secrets
import shutil
import signal
import tempfile
import threading
import time
from pathlib import Path

import pytest
import torch

from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import occupancy_uniqueness, uniqueness, uniqueness_from_gmms
from torchrl_opc.data import TrajectoryStore
from torchrl_opc.modules import PolicyPopulation, PolicySpec

ray = pytest.importorskip("ray")

# One worker runs the module (`pytest -n auto --dist loadgroup`): one local Ray, not one per worker.
pytestmark = pytest.mark.xdist_group("ray")


@pytest.fixture(scope="module", autouse=True)
def local_ray(monkeypatch_module):
    """One local Ray for the module (the collector joins a running Ray and leaves it running).

    Its session files (logs, sockets) go to a temp dir of its own, removed after: Ray
    otherwise leaves a ``ray/session_*`` folder in the system temp dir. The dir is made
    by ``mkdtemp`` (a short path: Ray's socket paths must stay under 108 bytes). Its workers
    run at the tests' own priority: Ray's default niceness (15) starves them beside a busy
    core (another pytest worker under ``-n auto``, a running experiment): its tests then took
    minutes each instead of seconds. Its authentication token is given by
    ``RAY_AUTH_TOKEN`` (Ray's token auth otherwise writes one to ``~/.ray/auth_token``).
    """
    monkeypatch_module.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
    temp_dir = tempfile.mkdtemp(prefix="ray_")
    try:
        ray.init(
            num_cpus=2,
            include_dashboard=False,
            log_to_driver=False,
            _temp_dir=temp_dir,
            _system_config={"worker_niceness": 0},
        )
        yield
    finally:
        ray.shutdown()
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as patch:
        yield patch


def population(env_name, num_policies, seed=0):
    spec = PolicySpec.for_env(env_name)
    return PolicyPopulation.uniform(
        spec, num_policies, generator=torch.Generator().manual_seed(seed)
    )


def collect(path, pop, env_name="hopper", **kwargs):
    kwargs.setdefault("progress", False)
    return PolicyPopulationCollector(env_name, pop, storage_dir=path, **kwargs).collect()


def same_store(a: TrajectoryStore, b: TrajectoryStore) -> bool:
    return a.meta == b.meta and bool((a.steps() == b.steps()).all())


@pytest.mark.parametrize("env_name", ["mountain_car", "hopper"])
def test_ray_store_is_bit_identical_to_the_local_one(env_name, tmp_path):
    pop = population(env_name, 7)
    kwargs = dict(trajectories_per_policy=2, policies_per_chunk=3, num_slots=4, seed=5)
    local = collect(tmp_path / "local", pop, env_name, **kwargs)
    remote = collect(
        tmp_path / "ray",
        pop,
        env_name,
        backend="ray",
        backend_options={"max_inflight": 2},
        **kwargs,
    )
    assert same_store(local, remote)
    TrajectoryStore.load(tmp_path / "ray", verify=True)


def _chunk_task_pids() -> list[int]:
    """Processes of Ray workers running a chunk task (Ray titles them ``ray::<function>``)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            cmdline = (proc / "cmdline").read_bytes()
        except (OSError, ValueError):
            continue
        if proc.name.isdigit() and b"ray::_collect_chunk_task" in cmdline:
            pids.append(int(proc.name))
    return pids


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the worker through /proc")
def test_a_worker_killed_mid_chunk_is_retried(tmp_path):
    pop = population("mountain_car", 8)
    # One slot per chunk: each chunk steps its 4 episodes one after the other, for seconds.
    kwargs = dict(policies_per_chunk=4, num_slots=1, seed=2)
    killed = []

    def kill_the_first_worker():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not killed:
            pids = _chunk_task_pids()
            if pids:
                time.sleep(0.5)  # mid-chunk
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            time.sleep(0.05)

    killer = threading.Thread(target=kill_the_first_worker)
    killer.start()
    remote = collect(
        tmp_path / "ray",
        pop,
        "mountain_car",
        backend="ray",
        backend_options={"max_retries": 2},
        **kwargs,
    )
    killer.join()
    assert killed, "no chunk task was found running"
    local = collect(tmp_path / "local", pop, "mountain_car", **kwargs)
    assert same_store(local, remote)


def test_an_interrupted_driver_resumes_with_nothing_lost_or_duplicated(tmp_path, monkeypatch):
    pop = population("hopper", 10)
    kwargs = dict(trajectories_per_policy=2, policies_per_chunk=3, seed=1)
    original = TrajectoryStore.write_chunk

    def interrupted_at_chunk_2(self, chunk, steps):
        if chunk == 2:
            raise KeyboardInterrupt("the driver is interrupted")
        original(self, chunk, steps)

    monkeypatch.setattr(TrajectoryStore, "write_chunk", interrupted_at_chunk_2)
    with pytest.raises(KeyboardInterrupt):
        collect(tmp_path / "ray", pop, backend="ray", **kwargs)
    monkeypatch.setattr(TrajectoryStore, "write_chunk", original)
    assert TrajectoryStore.load(tmp_path / "ray").num_complete_chunks == 2
    resumed = PolicyPopulationCollector(
        "hopper", pop, storage_dir=tmp_path / "ray", backend="ray", progress=False, **kwargs
    )
    assert [int(c["collector", "traj_ids"].min()) for c in resumed] == [12, 18]
    assert same_store(collect(tmp_path / "local", pop, **kwargs), resumed.store)
    TrajectoryStore.load(tmp_path / "ray", verify=True)


def test_bad_backend_arguments_are_refused():
    pop = population("reacher", 2)
    with pytest.raises(ValueError, match="backend must be one of"):
        PolicyPopulationCollector("reacher", pop, backend="dask")
    with pytest.raises(ValueError, match='backend_options are options of backend="ray"'):
        PolicyPopulationCollector("reacher", pop, backend_options={"max_inflight": 2})
    with pytest.raises(ValueError, match=r"unknown keys \['workers'\]"):
        PolicyPopulationCollector("reacher", pop, backend="ray", backend_options={"workers": 2})
    with pytest.raises(ValueError, match="max_inflight"):
        PolicyPopulationCollector(
            "reacher", pop, backend="ray", backend_options={"max_inflight": 0}
        )
    with pytest.raises(TypeError, match="remote_config"):
        PolicyPopulationCollector(
            "reacher", pop, backend="ray", backend_options={"remote_config": 1}
        )


def test_ray_fitted_scores_equal_the_local_ones(tmp_path, monkeypatch):
    store = collect(
        tmp_path, population("hopper", 9), trajectories_per_policy=2, policies_per_chunk=3
    )
    kwargs = dict(reference=5, num_particles=32, entropy_particles=64, stride=2, seed=1)
    local = occupancy_uniqueness(store, **kwargs)
    remote = occupancy_uniqueness(
        store, executor="ray", executor_options={"max_inflight": 2}, **kwargs
    )
    assert (local == remote).all()
    gmms = local["gmm"]
    monkeypatch.setattr(uniqueness, "RAY_SCORE_BLOCK", 4)  # three scoring tasks
    scored = uniqueness_from_gmms(gmms, reference=4, seed=2, executor="ray")
    assert (scored == uniqueness_from_gmms(gmms, reference=4, seed=2)).all()


def test_curate_through_ray_gives_the_local_dataset(tmp_path):
    from torchrl_opc.pipeline import curate

    kwargs = dict(num_policies=60, fraction=0.1, stride=2, seed=4, progress=False)
    local = curate("hopper", tmp_path / "local", **kwargs)
    remote = curate("hopper", tmp_path / "ray", backend="ray", **kwargs)
    assert torch.equal(local.policy_ids, remote.policy_ids)
    assert torch.equal(local.all_scores, remote.all_scores)
