"""Trust and faults: loading never runs code, saving never deletes, damage is detected.

Every load site gets a planted pickle payload whose ``__reduce__`` creates a
marker file; the marker must never appear. Saving over a user's files is
refused. Truncated or altered files are refused with a message naming them.
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch

from torchrl_opc._checks import check_seed
from torchrl_opc._io import DirectoryLock, atomic_write, read_json, write_json_atomic
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import CuratedDataset, select_top
from torchrl_opc.data import TrajectoryStore
from torchrl_opc.envs import make_env
from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicyPopulation, PolicySpec
from torchrl_opc.optim import PGPE
from torchrl_opc.trainers import PGPETrainer
from torchrl_opc.trainers.pgpe import CHECKPOINT_FORMAT, CHECKPOINT_VERSION

ENV = "reacher"
KWARGS = dict(trajectories_per_policy=2, policies_per_chunk=2, seed=1, progress=False)


class Payload:
    """Unpickling it creates the file ``marker`` (what an attacker's code could do)."""

    def __init__(self, marker) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def population(num_policies=5, seed=0):
    spec = PolicySpec.for_env(ENV)
    return PolicyPopulation.uniform(
        spec, num_policies, generator=torch.Generator().manual_seed(seed)
    )


def collector(path, pop=None, **kwargs):
    return PolicyPopulationCollector(
        ENV, population() if pop is None else pop, storage_dir=path, **{**KWARGS, **kwargs}
    )


def file_states(root):
    """``{relative path: sha256}`` of every file under ``root``."""
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A complete store of the test population, and its trajectories."""
    path = tmp_path_factory.mktemp("reference") / "store"
    store = collector(path).collect()
    return path, store.trajectories().clone()


# ---------------------------------------------------------------- 1. no code on load


def test_store_load_and_resume_never_unpickle(tmp_path, reference):
    marker = tmp_path / "pwned"
    payload = pickle.dumps(Payload(marker))
    for name in ("complete", "partial"):
        path = tmp_path / name
        run = collector(path)
        chunks = iter(run)
        next(chunks)
        if name == "complete":
            list(chunks)
        else:
            chunks.close()
        for planted in (
            "prefetch.pkl",
            "other.pickle",
            "storage/other.pickle",
            "storage/next/other.pickle",
            "writer/other.pickle",
        ):
            (path / planted).parent.mkdir(parents=True, exist_ok=True)
            (path / planted).write_bytes(payload)
        (path / "storage" / "storage_metadata.json").write_text("{}")
        store = TrajectoryStore.load(path, verify=True)
        if name == "complete":
            assert (store.trajectories() == reference[1]).all()
            store.buffer.sample(3)
        resumed = collector(path).collect()
        assert (resumed.trajectories() == reference[1]).all()
    assert not marker.exists()


def test_dataset_load_never_unpickles(tmp_path):
    marker = tmp_path / "pwned"
    pop = population(10)
    scores = torch.arange(10.0)
    path = tmp_path / "curated"
    CuratedDataset.from_scores(pop, scores, select_top(scores, 0.2), "OPC").save(path)
    buffer = io.BytesIO()
    torch.save(
        {"params": Payload(marker), "policy_id": torch.zeros(1), "all_scores": scores}, buffer
    )
    data = buffer.getvalue()
    (path / "tensors.pt").write_bytes(data)
    meta = json.loads((path / "meta.json").read_text())
    meta["files"]["tensors.pt"] = {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (path / "meta.json").write_text(json.dumps(meta))  # an attacker rewrites the checksum too
    with pytest.raises(ValueError, match="tensors.pt"):
        CuratedDataset.load(path)
    (path / "tensors").mkdir()
    (path / "tensors" / "other.pickle").write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(ValueError):
        CuratedDataset.load(path)
    assert not marker.exists()


def _pgpe_trainer(generations, path=None, pgpe_seed=0, seed=0):
    torch.manual_seed(0)
    spec = PolicySpec.for_env("mountain_car")
    pgpe = PGPE(2, 4, seed=pgpe_seed)
    trainer = PGPETrainer(
        pgpe,
        LatentDecoderActor(PolicyAutoencoder(spec.num_params, latent_dim=2), spec),
        make_env("mountain_car", "standard", num_envs=4, seed=0),
        generations=generations,
        max_steps=20,
        save_trainer_file=path,
        seed=seed,
        progress_bar=False,
    )
    return trainer, pgpe


def _write_checkpoint(path, state=None, payload=None):
    """A checkpoint file holding ``state`` (or raw ``payload`` bytes) with a valid checksum."""
    if payload is None:
        buffer = io.BytesIO()
        torch.save(state, buffer)
        payload = buffer.getvalue()
    record = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "size": len(payload),
        "sha256": hashlib.sha256(payload).hexdigest(),
        "payload": torch.frombuffer(bytearray(payload), dtype=torch.uint8),
    }
    torch.save(record, path)


def test_trainer_checkpoint_load_never_unpickles(tmp_path):
    marker = tmp_path / "pwned"
    trainer, _ = _pgpe_trainer(2)
    # a payload inside the checked state, with a valid checksum
    state = trainer.state_dict()
    state["episode_steps_log"] = {"env_steps": Payload(marker)}
    _write_checkpoint(tmp_path / "inner", state)
    # a payload as the whole file
    torch.save({"format": CHECKPOINT_FORMAT, "x": Payload(marker)}, tmp_path / "outer")
    # a torchrl.checkpoint-style directory with pickled components
    old = tmp_path / "old"
    (old / "components" / "0000-loss_module" / "state").mkdir(parents=True)
    (old / "components" / "0000-loss_module" / "state" / "other.pickle").write_bytes(
        pickle.dumps(Payload(marker))
    )
    (old / "manifest.json").write_text("{}")
    for path in ("inner", "outer", "old"):
        with pytest.raises(ValueError, match=path):
            trainer.load_from_file(tmp_path / path)
    assert not marker.exists()


def test_trainer_resume_leaves_the_global_rng_alone(tmp_path):
    path = tmp_path / "ckpt"
    trainer, _ = _pgpe_trainer(2, path)
    trainer.train()
    torch.manual_seed(1234)
    np.random.seed(1234)
    before = torch.random.get_rng_state(), np.random.get_state()[1].copy()
    resumed, resumed_pgpe = _pgpe_trainer(2, path, pgpe_seed=9)
    torch.random.set_rng_state(before[0])
    resumed.load_from_file(path)
    assert torch.equal(torch.random.get_rng_state(), before[0])
    assert np.array_equal(np.random.get_state()[1], before[1])
    assert resumed_pgpe.generation == 2


# ---------------------------------------------------------------- 2. saving never deletes


def test_dataset_save_refuses_what_it_did_not_write(tmp_path):
    pop = population(10)
    scores = torch.arange(10.0)
    data = CuratedDataset.from_scores(pop, scores, select_top(scores, 0.2), "OPC")
    thesis = tmp_path / "thesis"
    thesis.mkdir()
    (thesis / "thesis.tex").write_text("\\section{Results}")
    with pytest.raises(ValueError, match="refusing to replace"):
        data.save(thesis)
    assert (thesis / "thesis.tex").read_text() == "\\section{Results}"
    with pytest.raises(ValueError, match="not a directory"):
        data.save(thesis / "thesis.tex")
    assert (thesis / "thesis.tex").read_text() == "\\section{Results}"
    # a dataset directory the user also put a file in
    path = tmp_path / "curated"
    data.save(path)
    (path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="notes.txt"):
        data.save(path)
    assert (path / "notes.txt").read_text() == "mine"
    (path / "notes.txt").unlink()
    # its own dataset is replaced, an empty directory adopted, and nothing left beside
    other = CuratedDataset.from_scores(pop, scores, torch.tensor([3, 1]), "APC")
    other.save(path)
    (tmp_path / "empty").mkdir()
    other.save(tmp_path / "empty")
    assert CuratedDataset.load(path).name == CuratedDataset.load(tmp_path / "empty").name == "APC"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["curated", "empty", "thesis"]
    assert sorted(p.name for p in path.iterdir()) == ["meta.json", "tensors.pt"]


def test_trainer_refuses_to_overwrite_user_files(tmp_path):
    thesis = tmp_path / "thesis"
    thesis.mkdir()
    (thesis / "thesis.tex").write_text("chapter 1")
    with pytest.raises(ValueError, match="refusing to overwrite"):
        _pgpe_trainer(1, thesis)
    with pytest.raises(ValueError, match="refusing to overwrite"):
        _pgpe_trainer(1, thesis / "thesis.tex")
    assert (thesis / "thesis.tex").read_text() == "chapter 1"
    # a file that appears at the checkpoint path during training is not overwritten either
    path = tmp_path / "ckpt"
    trainer, pgpe = _pgpe_trainer(3, path)

    def user_writes():
        if path.is_file() and path.read_bytes() != b"not yours":  # after the first save
            path.unlink()
            path.write_text("not yours")

    trainer.register_op("post_steps", user_writes)
    with pytest.raises(ValueError, match="refusing to overwrite"):
        trainer.train()
    assert path.read_text() == "not yours"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt", "thesis"]


# ---------------------------------------------------------------- 3. damage is detected


def test_truncated_or_altered_store_files_are_refused(tmp_path, reference):
    path = tmp_path / "store"
    collector(path).collect()
    observation = path / "storage" / "observation.memmap"
    size = observation.stat().st_size
    with open(observation, "r+b") as file:
        file.truncate(size // 2)
    with pytest.raises(ValueError, match=r"observation\.memmap.*bytes, expected"):
        TrajectoryStore.load(path)
    with pytest.raises(ValueError, match=r"observation\.memmap"):
        collector(path).collect()
    assert observation.stat().st_size == size // 2  # loading never writes
    with open(observation, "r+b") as file:
        file.truncate(size)  # back to size, but zeros: only the checksums can tell
    TrajectoryStore.load(path)  # the fast size check passes
    with pytest.raises(ValueError, match=r"observation\.memmap.*SHA-256"):
        TrajectoryStore.load(path, verify=True)
    (path / "storage" / "mask.memmap").unlink()
    with pytest.raises(ValueError, match=r"mask\.memmap.*missing"):
        TrajectoryStore.load(path)


def test_loading_a_store_never_writes(tmp_path):
    path = tmp_path / "store"
    collector(path).collect()
    before = file_states(path)
    store = TrajectoryStore.load(path, verify=True)
    data = store.trajectories()
    data["observation"].zero_()  # in memory only: the files are mapped copy-on-write
    assert (data["observation"] == 0).all()
    store.buffer.sample(4)
    assert file_states(path) == before
    assert (TrajectoryStore.load(path).trajectories()["observation"] != 0).any()


def test_damaged_dataset_is_refused(tmp_path):
    pop = population(10)
    scores = torch.arange(10.0)
    path = tmp_path / "curated"
    CuratedDataset.from_scores(pop, scores, select_top(scores, 0.2), "OPC").save(path)
    tensors = path / "tensors.pt"
    data = tensors.read_bytes()
    tensors.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"tensors\.pt.*bytes, expected"):
        CuratedDataset.load(path)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    tensors.write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match=r"tensors\.pt.*SHA-256"):
        CuratedDataset.load(path)
    (path / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"meta\.json.*not valid JSON"):
        CuratedDataset.load(path)


def test_damaged_trainer_checkpoint_is_refused(tmp_path):
    path = tmp_path / "ckpt"
    trainer, _ = _pgpe_trainer(2, path)
    trainer.train()
    data = path.read_bytes()
    fresh, fresh_pgpe = _pgpe_trainer(2)
    center = fresh_pgpe.center.detach().clone()
    damaged = tmp_path / "damaged"
    damaged.write_bytes(data[: len(data) - 200])
    with pytest.raises(ValueError, match="damaged"):
        fresh.load_from_file(damaged)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="damaged"):
        fresh.load_from_file(damaged)
    for name, value in (("pgpe.center", float("nan")), ("pgpe.stdev", float("inf"))):
        state = trainer.state_dict()
        state["loss_module"][name] = torch.full((2,), value)
        _write_checkpoint(damaged, state)
        with pytest.raises(ValueError, match="NaN or infinite"):
            fresh.load_from_file(damaged)
    state = trainer.state_dict()
    state["loss_module"]["pgpe.stdev"] = torch.tensor([1.0, -1.0])
    _write_checkpoint(damaged, state)
    with pytest.raises(ValueError, match="stdev must be a finite"):
        fresh.load_from_file(damaged)
    assert torch.equal(fresh_pgpe.center.detach(), center) and fresh_pgpe.generation == 0
    with pytest.raises(ValueError, match="does not exist"):
        fresh.load_from_file(tmp_path / "missing")


def test_pgpe_refuses_non_finite_states():
    source = PGPE(3, 4, seed=0)
    source.ask()
    source.tell(torch.randn(4, generator=torch.Generator().manual_seed(0)))
    target = PGPE(3, 4, seed=1)
    center = target.center.detach().clone()
    for name in ("center", "stdev"):
        state = source.state_dict()
        state[name] = torch.tensor([0.5, float("nan"), 1.0])
        with pytest.raises(ValueError, match=f"state's {name} must be a finite"):
            target.load_state_dict(state)
    state = source.state_dict()
    adam = state["_extra_state"]["center_optimizer"]["state"][0]
    adam["exp_avg_sq"] = adam["exp_avg_sq"].clone().fill_(float("inf"))
    with pytest.raises(ValueError, match="NaN or infinite"):
        target.load_state_dict(state)
    state = source.state_dict()
    state["_extra_state"]["generation"] = -3
    with pytest.raises(ValueError, match="generation"):
        target.load_state_dict(state)
    assert torch.equal(target.center.detach(), center) and target.generation == 0


# ---------------------------------------------------------------- 4. unresumable first chunk


def test_kill_after_the_memmaps_exist_before_chunk_0_commits(tmp_path, reference, monkeypatch):
    path = tmp_path / "store"
    original = TrajectoryStore._open

    def killed(self, *, writable):
        if writable:
            raise KeyboardInterrupt("killed after the storage files were created")
        return original(self, writable=writable)

    monkeypatch.setattr(TrajectoryStore, "_open", killed)
    with pytest.raises(KeyboardInterrupt):
        collector(path).collect()
    monkeypatch.setattr(TrajectoryStore, "_open", original)
    assert (path / "storage" / "observation.memmap").is_file()
    assert json.loads((path / "meta.json").read_text())["completed_chunks"] == []
    # a kill in the middle of creating them: one file short, another with garbage
    with open(path / "storage" / "action.memmap", "r+b") as file:
        file.truncate(7)
    (path / "storage" / "mask.memmap").write_bytes(b"\x01" * 100)
    store = collector(path).collect()
    assert (store.trajectories() == reference[1]).all()
    TrajectoryStore.load(path, verify=True)


def test_kill_after_a_chunk_is_written_before_it_commits(tmp_path, reference, monkeypatch):
    path = tmp_path / "store"
    original = TrajectoryStore.save_meta

    def killed(self):
        if "1" in self.meta["chunks"]:
            raise KeyboardInterrupt("killed before chunk 1 committed")
        original(self)

    monkeypatch.setattr(TrajectoryStore, "save_meta", killed)
    with pytest.raises(KeyboardInterrupt):
        collector(path).collect()
    monkeypatch.setattr(TrajectoryStore, "save_meta", original)
    assert json.loads((path / "meta.json").read_text())["completed_chunks"] == [0]
    assert len(TrajectoryStore.load(path)) == 4  # only the committed items are sampled
    store = collector(path).collect()
    assert (store.trajectories() == reference[1]).all()
    TrajectoryStore.load(path, verify=True)


# ---------------------------------------------------------------- 5. NaN/inf into PGPE


@pytest.mark.parametrize("shaping", ["centered_ranking", "normalize"])
def test_huge_finite_fitnesses_give_finite_updates(shaping):
    pgpe = PGPE(2, 4, fitness_shaping=shaping, seed=0)
    for fitness in ([3e38, 3e38, 3e38, 0.0], [3e38, 1.0, -3e38, 0.0], [1e300, -1e300, 0.0, 5.0]):
        pgpe.ask()
        pgpe.tell(torch.tensor(fitness, dtype=torch.float64))
        assert torch.isfinite(pgpe.center).all() and torch.isfinite(pgpe.stdev).all()


def test_overflowing_raw_fitness_update_is_refused():
    pgpe = PGPE(2, 4, fitness_shaping="none", seed=0)
    pgpe.ask()
    with pytest.raises(ValueError, match="overflow float32"):
        pgpe.tell(torch.tensor([3e38, 3e38, 3e38, 0.0]))
    assert torch.equal(pgpe.center.detach(), torch.zeros(2))
    pgpe.tell(torch.tensor([3.0, 1.0, -2.0, 0.0]))
    assert torch.isfinite(pgpe.center).all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(center_init=float("nan")), "center_init"),
        (dict(center_init=torch.tensor([0.0, float("inf")])), "center_init"),
        (dict(center_init="zero"), "center_init"),
        (dict(stdev_init=float("inf")), "stdev_init"),
        (dict(stdev_init=-1.0), "stdev_init"),
        (dict(center_lr=float("inf")), "center_lr"),
        (dict(center_lr="0.1"), "center_lr"),
        (dict(stdev_lr=float("nan")), "stdev_lr"),
        (dict(stdev_lr=0.0), "stdev_lr"),
        (dict(max_stdev_change=float("inf")), "max_stdev_change"),
        (dict(min_stdev=float("nan")), "min_stdev"),
        (dict(lr_decay=float("nan")), "lr_decay"),
        (dict(betas=(1.0, 0.999)), r"betas\[0\]"),
        (dict(betas=(0.1, float("nan"))), r"betas\[1\]"),
        (dict(betas=0.9), "betas"),
        (dict(seed=-1), "seed"),
    ],
)
def test_pgpe_refuses_bad_hyperparameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PGPE(2, 4, **kwargs)


def test_pgpe_refuses_non_finite_fitness():
    pgpe = PGPE(2, 4, seed=0)
    pgpe.ask()
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError, match="fitness must be 4 finite values"):
            pgpe.tell(torch.tensor([0.0, bad, 1.0, 2.0], dtype=torch.float64))


# ---------------------------------------------------------------- 6. mismatched inputs


@pytest.mark.parametrize(
    ("ids", "match"),
    [
        ([-1, 2], r"in \[0, 10\)"),
        ([10], r"in \[0, 10\)"),
        ([1.7], "integer"),
        (torch.tensor([1.0, 2.0]), "integer"),
        ([True], "integer"),
        ([0, 3, 0], "distinct"),
        ([], "non-empty"),
        ([[0, 1]], "1-D"),
        ("abc", "integer"),
    ],
)
def test_from_scores_refuses_bad_ids(ids, match):
    pop = population(10)
    with pytest.raises(ValueError, match=match):
        CuratedDataset.from_scores(pop, torch.zeros(10), ids, "OPC")


# ---------------------------------------------------------------- 7. concurrent writers


def test_second_collector_on_one_directory_is_refused(tmp_path, reference):
    path = tmp_path / "store"
    first = iter(collector(path))
    next(first)  # the first collector is mid-collection
    with pytest.raises(RuntimeError, match=r"store.*locked by another writer"):
        list(collector(path))
    first.close()  # abandoning the iteration releases the lock
    assert (collector(path).collect().trajectories() == reference[1]).all()


def test_a_lock_held_by_another_process_is_refused(tmp_path):
    path = tmp_path / "store"
    path.mkdir()
    script = (
        "import fcntl, os, sys, time\n"
        "fd = os.open(os.path.join(sys.argv[1], '.lock'), os.O_RDWR | os.O_CREAT)\n"
        "fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\n"
        "print('locked', flush=True)\n"
        "time.sleep(60)\n"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", script, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RuntimeError, match="locked by another writer"):
            collector(path).collect()
        with pytest.raises(RuntimeError, match="locked by another writer"):
            DirectoryLock(path, "testing").acquire()
    finally:
        holder.kill()
        holder.wait()
    with DirectoryLock(path, "testing") as lock:
        assert lock.held


def test_concurrent_atomic_writes_never_collide(tmp_path):
    path = tmp_path / "meta.json"
    errors = []

    def writer(index):
        try:
            for step in range(25):
                write_json_atomic(path, {"writer": index, "step": step, "pad": "x" * 4096})
                read_json(path, "test file")
        except Exception as error:  # pragma: no cover - the failure being tested
            errors.append(error)

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors
    assert read_json(path, "test file")["step"] == 24
    assert [p.name for p in tmp_path.iterdir()] == ["meta.json"]  # no temporary left


def test_atomic_write_keeps_the_old_file_on_error(tmp_path):
    path = tmp_path / "file.bin"
    atomic_write(path, lambda file: file.write(b"old"))

    def fails(file):
        file.write(b"partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, fails)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["file.bin"]


# ---------------------------------------------------------------- 8. clear errors


@pytest.mark.parametrize("seed", [-1, "0", 1.0, 2.5, True, 2**70, None])
def test_bad_seeds_are_refused_everywhere(seed, tmp_path):
    with pytest.raises(ValueError, match="seed must be an int"):
        check_seed("seed", seed)
    with pytest.raises(ValueError, match="seed must be an int"):
        collector(tmp_path / "store", seed=seed)
    with pytest.raises(ValueError, match="seed must be an int"):
        PGPE(2, 4, seed=seed)
    with pytest.raises(ValueError, match="seed must be an int"):
        _pgpe_trainer(1, seed=seed)
    with pytest.raises(ValueError, match="seed must be an int"):
        collector(tmp_path / "other").set_seed(seed)


def test_good_seeds_are_accepted():
    assert check_seed("seed", np.int64(3)) == 3
    assert check_seed("seed", 2**63 - 1) == 2**63 - 1
    assert PGPE(2, 4, seed=2**63 - 1).generation == 0
    with pytest.raises(ValueError, match="seed \\+ generations"):
        _pgpe_trainer(2, seed=2**63 - 1)


def test_garbage_metadata_and_file_paths_are_named(tmp_path):
    path = tmp_path / "store"
    collector(path).collect()
    (path / "meta.json").write_text('{"completed_chunks": [0, ')
    for load in (lambda: TrajectoryStore.load(path), lambda: collector(path).collect()):
        with pytest.raises(ValueError, match=r"meta\.json.*not valid JSON"):
            load()
    (path / "meta.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"meta\.json.*expected a JSON object"):
        TrajectoryStore.load(path)
    (path / "meta.json").write_text(json.dumps({"completed_chunks": [0], "num_policies": 5}))
    with pytest.raises(ValueError, match="older torchrl_opc"):
        TrajectoryStore.load(path)
    a_file = tmp_path / "a_file"
    a_file.write_text("data")
    with pytest.raises(ValueError, match="is a file"):
        collector(a_file)
    with pytest.raises(ValueError, match="is a file"):
        TrajectoryStore.load(a_file)
    assert a_file.read_text() == "data"
