"""Trust and faults: loading never runs code, saving never deletes, damage is detected.

Every load site gets a planted pickle payload whose ``__reduce__`` creates a
marker file; the marker must never appear. Saving over a user's files is
refused. Truncated or altered files are refused with a message naming them.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import pickle
import re
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_opc._checks import check_seed
from torchrl_opc._io import (
    DirectoryLock,
    LockedError,
    atomic_write,
    read_json,
    write_json_atomic,
)
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import CuratedDataset, select_top
from torchrl_opc.data import MASK_KEY, TRAJECTORY_KEY, TrajectoryStore
from torchrl_opc.envs import make_env
from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicyPopulation, PolicySpec
from torchrl_opc.optim import PGPE
from torchrl_opc.trainers import CompressionTrainer, PGPETrainer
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
    # the payload inside the record the loader reads, with a valid checksum
    record = {
        "format": "torchrl_opc.CuratedDataset",
        "format_version": 3,
        "size": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "payload": torch.frombuffer(bytearray(data), dtype=torch.uint8),
    }
    torch.save(record, path / "tensors.pt")
    with pytest.raises(ValueError, match=r"tensors\.pt.*cannot be read as tensors"):
        CuratedDataset.load(path)
    # the payload as the whole file, under a version-2 meta.json naming its checksum
    (path / "tensors.pt").write_bytes(data)
    meta = {
        "format": "torchrl_opc.CuratedDataset",
        "format_version": 2,
        "name": "OPC",
        "size": 1,
        "num_policies": 10,
        "files": {"tensors.pt": {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}},
    }
    (path / "meta.json").write_text(json.dumps(meta))  # an attacker rewrites the checksum too
    with pytest.raises(ValueError, match=r"tensors\.pt.*cannot be read as tensors"):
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
    state["collector"] = {"generation": Payload(marker)}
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
    (path / "storage" / "action.memmap").unlink()
    with pytest.raises(ValueError, match=r"action\.memmap.*missing"):
        TrajectoryStore.load(path)


def _flip_a_bit(file: Path, offset: int = 100) -> None:
    with open(file, "r+b") as handle:
        handle.seek(offset)
        byte = handle.read(1)
        handle.seek(offset)
        handle.write(bytes([byte[0] ^ 1]))


def test_a_finished_store_is_verified_before_a_collector_serves_it(tmp_path):
    """A second collect() on a finished store with a flipped bit returned it: refused, naming
    the file (verify=False serves it, as asked); verified once per process and file state."""
    path = tmp_path / "store"
    store = collector(path).collect()
    store.verify(once=True)  # already verified by collect: a no-op
    _flip_a_bit(path / "storage" / "action.memmap")
    with pytest.raises(ValueError, match=r"action\.memmap.*SHA-256"):
        collector(path).collect()
    assert collector(path, verify=False).collect().num_steps == store.num_steps
    # the once-per-process check is keyed by each file's size and time: an edit is seen
    with pytest.raises(ValueError, match=r"action\.memmap.*SHA-256"):
        TrajectoryStore.load(path).verify(once=True)
    with pytest.raises(TypeError, match="verify must be a bool"):
        collector(path, verify="yes")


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
    with pytest.raises(ValueError, match=r"tensors\.pt.*cannot be read.*damaged"):
        CuratedDataset.load(path)
    record = torch.load(io.BytesIO(data), weights_only=True)
    record["payload"][len(record["payload"]) // 2] ^= 0xFF
    torch.save(record, tensors)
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
    # resuming into it said "not a PGPETrainer checkpoint ... choose another path"
    message = r"cannot be read \(truncated or overwritten\): the PGPETrainer checkpoint is damaged"
    with pytest.raises(ValueError, match=message):
        _pgpe_trainer(2, damaged)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="damaged"):
        fresh.load_from_file(damaged)
    for name, value in (("pgpe.center", float("nan")), ("pgpe.stdev", float("inf"))):
        state = trainer.state_dict()
        state["loss_module"][name] = torch.full((2,), value)
        _write_checkpoint(damaged, state)
        with pytest.raises(ValueError, match=f"damaged.*{name} must be a finite"):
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


def test_kill_after_chunk_0_is_written_before_it_commits(tmp_path, reference, monkeypatch):
    path = tmp_path / "store"
    original = TrajectoryStore.save_meta

    def killed(self, meta=None):
        if (self.meta if meta is None else meta)["chunks"]:
            raise KeyboardInterrupt("killed after the data of chunk 0, before its commit")
        original(self, meta)

    monkeypatch.setattr(TrajectoryStore, "save_meta", killed)
    with pytest.raises(KeyboardInterrupt):
        collector(path).collect()
    monkeypatch.setattr(TrajectoryStore, "save_meta", original)
    assert (path / "storage" / "observation.memmap").stat().st_size > 0
    assert json.loads((path / "meta.json").read_text())["chunks"] == []
    assert len(TrajectoryStore.load(path)) == 0  # nothing committed, nothing read
    # a kill in the middle of writing them: one file short, another with garbage
    with open(path / "storage" / "action.memmap", "r+b") as file:
        file.truncate(7)
    (path / "storage" / "observation.memmap").write_bytes(b"\x01" * 100_000)
    store = collector(path).collect()
    assert (store.trajectories() == reference[1]).all()
    TrajectoryStore.load(path, verify=True)


def test_kill_after_a_chunk_is_written_before_it_commits(tmp_path, reference, monkeypatch):
    path = tmp_path / "store"
    original = TrajectoryStore.save_meta

    def killed(self, meta=None):
        if len((self.meta if meta is None else meta)["chunks"]) > 1:
            raise KeyboardInterrupt("killed before chunk 1 committed")
        original(self, meta)

    monkeypatch.setattr(TrajectoryStore, "save_meta", killed)
    with pytest.raises(KeyboardInterrupt):
        collector(path).collect()
    monkeypatch.setattr(TrajectoryStore, "save_meta", original)
    assert len(json.loads((path / "meta.json").read_text())["chunks"]) == 1
    assert len(TrajectoryStore.load(path)) == 4  # only the committed trajectories are read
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
    with pytest.raises(LockedError, match=r"store.*locked by another writer"):
        list(collector(path))
    first.close()  # abandoning the iteration releases the lock
    assert (collector(path).collect().trajectories() == reference[1]).all()


def test_lock_files_that_are_links_and_linked_work_dirs_are_refused(tmp_path):
    """A dangling .stage.lock link was followed (a file made outside the work dir); a work
    dir that is a loop of links gave a bare FileExistsError."""
    from torchrl_opc.pipeline import curate

    work = tmp_path / "work"
    work.mkdir()
    outside = tmp_path / "outside.txt"
    (work / ".stage.lock").symlink_to(outside)
    with pytest.raises(ValueError, match=r"\.stage\.lock.* is a symbolic link; refusing"):
        curate(ENV, work, num_policies=20, score="APC", k=3, progress=False)
    assert not outside.exists()
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    with pytest.raises(ValueError, match="symbolic link to nowhere"):
        curate(ENV, loop, num_policies=20, score="APC", k=3, progress=False)


def test_a_finished_stage_reads_back_on_a_read_only_file_system(tmp_path, monkeypatch):
    """Creating .stage.lock failed with EROFS, so a finished stage could not be read back."""
    import errno

    from torchrl_opc import _io
    from torchrl_opc.pipeline import curate

    args = dict(num_policies=20, fraction=0.2, score="APC", k=3, progress=False)
    made = curate(ENV, tmp_path / "work", **args)
    (tmp_path / "work" / ".stage.lock").unlink()  # as if copied to a read-only mount
    real_open = os.open

    def read_only(path, flags, *rest):
        if flags & (os.O_RDWR | os.O_WRONLY | os.O_CREAT):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_open(path, flags, *rest)

    monkeypatch.setattr(_io.os, "open", read_only)
    again = curate(ENV, tmp_path / "work", **args)
    assert torch.equal(again.policy_ids, made.policy_ids)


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
        with pytest.raises(LockedError, match="locked by another writer"):
            collector(path).collect()
        with pytest.raises(LockedError, match="locked by another writer"):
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


# ---------------------------------------------------------------- 7b. atomic saves, read-only views


def _dataset(ids=(3, 1), name="APC"):
    return CuratedDataset.from_scores(population(10), torch.arange(10.0), list(ids), name)


def _same(a, b):
    return (
        a.name == b.name
        and torch.equal(a.params, b.params)
        and torch.equal(a.policy_ids, b.policy_ids)
        and torch.equal(a.all_scores, b.all_scores)
    )


def _killed_replace(monkeypatch, at):
    """Make the ``at``-th ``os.replace`` raise ``KeyboardInterrupt`` (a kill at that rename)."""
    original, calls = os.replace, []

    def replace(src, dst, *args, **kwargs):
        calls.append(dst)
        if len(calls) == at:
            raise KeyboardInterrupt(f"killed at the rename onto {dst}")
        return original(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", replace)
    return calls


def _write_v2(path, data):
    """``data`` saved as a format-version-2 dataset (meta.json holding the checksum)."""
    path.mkdir()
    buffer = io.BytesIO()
    torch.save(
        {"params": data.params, "policy_id": data.policy_ids, "all_scores": data.all_scores},
        buffer,
    )
    payload = buffer.getvalue()
    (path / "tensors.pt").write_bytes(payload)
    meta = {
        "format": "torchrl_opc.CuratedDataset",
        "format_version": 2,
        "name": data.name,
        "size": len(data.policy_ids),
        "num_policies": len(data.all_scores),
        "files": {
            "tensors.pt": {"size": len(payload), "sha256": hashlib.sha256(payload).hexdigest()}
        },
    }
    (path / "meta.json").write_text(json.dumps(meta))


def test_a_full_disk_is_named_and_the_next_save_completes(tmp_path):
    """A write past the file size limit (a full disk's error, without mounting one) inside
    torch.save said "unexpected pos ..."; it says which file and that the disk is full, and
    leaves a folder that holds no dataset, which the next save completes."""
    path = tmp_path / "curated"
    script = (
        "import resource, signal, sys, torch\n"
        "from torchrl_opc.curation import CuratedDataset\n"
        "from torchrl_opc.modules import PolicyPopulation, PolicySpec\n"
        "pop = PolicyPopulation.uniform(PolicySpec.for_env('reacher'), 10, "
        "generator=torch.Generator().manual_seed(0))\n"
        "data = CuratedDataset.from_scores(pop, torch.arange(10.0), [3, 1], 'APC')\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))\n"
        "try:\n"
        "    data.save(sys.argv[1])\n"
        "except OSError as error:\n"
        "    print(error)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script, str(path)], capture_output=True, text=True, check=True
    )
    assert f"could not write {str(path / 'tensors.pt')!r}: File too large" in out.stdout
    assert "the disk or the file size limit is full" in out.stdout
    assert sorted(p.name for p in path.iterdir()) == ["meta.json"]  # no temporary file left
    assert not CuratedDataset.is_saved(path)
    data = _dataset()
    data.save(path)
    assert _same(CuratedDataset.load(path), data)


def test_dataset_save_killed_at_any_step_leaves_the_old_or_the_new(tmp_path, monkeypatch):
    old, new = _dataset((3, 1), "APC"), _dataset((0, 5, 7), "OPC")
    # over a dataset of this version: one rename, the commit
    path = tmp_path / "curated"
    old.save(path)
    calls = _killed_replace(monkeypatch, 1)
    with pytest.raises(KeyboardInterrupt):
        new.save(path)
    monkeypatch.undo()
    assert [c.name for c in map(Path, calls)] == ["tensors.pt"]
    assert _same(CuratedDataset.load(path), old)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["curated"]
    assert sorted(p.name for p in path.iterdir()) == ["meta.json", "tensors.pt"]
    new.save(path)
    assert _same(CuratedDataset.load(path), new)
    # a new dataset: killed at either rename, no dataset and nothing stray; saving again works
    for at in (1, 2):
        fresh = tmp_path / f"fresh{at}"
        _killed_replace(monkeypatch, at)
        with pytest.raises(KeyboardInterrupt):
            new.save(fresh)
        monkeypatch.undo()
        with pytest.raises(ValueError, match="meta.json|no tensors.pt, so a save there was"):
            CuratedDataset.load(fresh)
        assert not [p for p in fresh.iterdir() if p.name.endswith(".tmp")]
        new.save(fresh)
        assert _same(CuratedDataset.load(fresh), new)
    # killed inside the write callback: the temporary file goes, the old dataset stays
    monkeypatch.setattr(
        "torchrl_opc._io.torch.save", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt)
    )
    with pytest.raises(KeyboardInterrupt):
        old.save(path)
    monkeypatch.undo()
    assert _same(CuratedDataset.load(path), new)
    assert sorted(p.name for p in path.iterdir()) == ["meta.json", "tensors.pt"]
    # over a version-2 dataset: killed at either rename, the old or the new loads
    for at, expected in ((1, old), (2, new)):
        legacy = tmp_path / f"legacy{at}"
        _write_v2(legacy, old)
        assert _same(CuratedDataset.load(legacy), old)
        _killed_replace(monkeypatch, at)
        with pytest.raises(KeyboardInterrupt):
            new.save(legacy)
        monkeypatch.undo()
        assert _same(CuratedDataset.load(legacy), expected)
        assert sorted(p.name for p in legacy.iterdir()) == ["meta.json", "tensors.pt"]
    # a leftover temporary file of a killed save does not block the next save
    (path / ".tensors.pt.abc123.tmp").write_bytes(b"partial")
    old.save(path)
    assert _same(CuratedDataset.load(path), old)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["curated", "fresh1", "fresh2", "legacy1", "legacy2"]
    )


def test_dataset_saved_through_a_symlink(tmp_path):
    data = _dataset()
    user = tmp_path / "user"
    user.mkdir()
    (user / "meta.json").write_text('{"mine": true}')
    (user / "tensors.pt").write_text("mine")
    link = tmp_path / "link"
    link.symlink_to(user)
    before = file_states(user)
    with pytest.raises(ValueError, match="refusing to replace"):
        data.save(link)
    assert file_states(user) == before  # nothing of the link's target deleted or written
    # a link to a dataset (or an empty directory): the dataset is saved in its target
    target = tmp_path / "target"
    target.mkdir()
    (tmp_path / "to_target").symlink_to(target)
    data.save(tmp_path / "to_target")
    assert (tmp_path / "to_target").is_symlink()
    assert _same(CuratedDataset.load(target), data)
    _dataset((4,), "OPC").save(tmp_path / "to_target")
    assert CuratedDataset.load(tmp_path / "to_target").name == "OPC"
    assert sorted(p.name for p in target.iterdir()) == ["meta.json", "tensors.pt"]
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="dangling.*does not exist"):
        data.save(tmp_path / "dangling")
    assert not (tmp_path / "nowhere").exists()


def _v3_tensors(path, **changes):
    from torchrl_opc._io import pack_checked

    data = _dataset()
    value = {
        "name": data.name,
        "size": 2,
        "num_policies": 10,
        "params": data.params,
        "policy_id": data.policy_ids,
        "all_scores": data.all_scores,
        **changes,
    }
    torch.save(pack_checked("torchrl_opc.CuratedDataset", 3, value), path / "tensors.pt")


def test_dataset_load_checks_sizes_and_finite_params(tmp_path):
    path = tmp_path / "curated"
    _dataset().save(path)
    for changes, match in (
        (dict(num_policies=11), "one score per policy"),
        (dict(all_scores=torch.zeros(2, 5)), "one score per policy"),
        (dict(params=torch.full((2, 1412), float("nan"))), "NaN, infinite"),
        (dict(size=3), "a dataset of 3 policies"),
        (dict(name=7), "no dataset name"),
    ):
        _v3_tensors(path, **changes)
        with pytest.raises(ValueError, match=rf"tensors\.pt.*{match}"):
            CuratedDataset.load(path)


def test_writing_through_the_collected_store_changes_no_file(tmp_path, reference):
    path = tmp_path / "store"
    run = collector(path)
    chunks = iter(run)
    next(chunks)
    run.store.buffer.storage.get(slice(None))["observation"].zero_()  # mid-collection
    list(chunks)
    store = run.collect()
    assert (store.trajectories() == reference[1]).all()
    before = file_states(path)
    store.trajectories()["observation"].zero_()
    store.trajectories()["action"].fill_(7.0)
    store.buffer.extend(store.buffer.storage.get(slice(0, 2)).clone().apply(torch.zeros_like))
    assert file_states(path) == before
    loaded = TrajectoryStore.load(path, verify=True)
    assert (loaded.trajectories() == reference[1]).all()


def _snapshot(root):
    """``{relative path: (mode, mtime)}`` of ``root`` and everything under it."""
    return {
        p.relative_to(root).as_posix(): (p.stat().st_mode, p.stat().st_mtime_ns)
        for p in [root, *sorted(root.rglob("*"))]
    }


def test_collecting_a_complete_store_writes_nothing(tmp_path, reference):
    path = tmp_path / "store"
    collector(path).collect()
    (path / ".lock").unlink()  # e.g. copied onto a read-only medium without it
    for directory in (path / "storage", path):
        directory.chmod(0o555)
    try:
        before = _snapshot(path)
        store = collector(path).collect()
        assert (store.trajectories() == reference[1]).all()
        assert len(collector(path)) == 0 and list(collector(path)) == []
        assert _snapshot(path) == before  # no new file (no lock file), no file touched
    finally:
        for directory in (path, path / "storage"):
            directory.chmod(0o755)


def test_write_chunk_and_meta_checks(tmp_path, reference):
    path = tmp_path / "store"
    collector(path).collect()
    before = file_states(path)
    store = TrajectoryStore.load(path)
    steps = store.steps().clone()
    ids = steps[TRAJECTORY_KEY]
    chunk_0 = steps[ids < 4]
    for chunk, data, match in (
        (3, chunk_0, "is complete"),
        (0, chunk_0, "chunk must be the next chunk"),
        (True, chunk_0, "chunk must be the next chunk"),
    ):
        with pytest.raises(ValueError, match=match):
            store.write_chunk(chunk, data)
    fresh = TrajectoryStore(tmp_path / "fresh", store.meta | {"chunks": [], "storage": None})
    for data, match in (
        (steps[ids < 2], r"chunk 0 holds trajectories \[0, 4\)"),  # a trajectory missing
        (steps[ids < 6], r"chunk 0 holds trajectories \[0, 4\)"),  # one of the next chunk
        (chunk_0.flip(0), r"chunk 0 holds trajectories \[0, 4\).*in order"),
        (chunk_0.exclude(*TRAJECTORY_KEY[:1]), "must hold"),
        (steps.view(-1, 1)[:4], "flat steps"),
    ):
        with pytest.raises(ValueError, match=match):
            fresh.write_chunk(0, data)
    fresh.write_chunk(0, chunk_0)
    with pytest.raises(ValueError, match="layout"):
        fresh.write_chunk(1, steps[(ids >= 4) & (ids < 8)].exclude("action"))
    assert file_states(path) == before
    good = json.loads((path / "meta.json").read_text())
    for change, match in (
        (lambda m: m["storage"].update(keys="x"), "malformed storage layout"),
        (lambda m: m["storage"]["keys"][0].update(shape=[True]), "malformed storage entry"),
        (lambda m: m["chunks"][0].update(items=[0, 3]), "chunk 0"),
        (lambda m: m["chunks"][1]["steps"].__setitem__(0, 1), "chunk 1"),
        (lambda m: m["chunks"][2]["sha256"].popitem(), "chunk 2"),
        (lambda m: m.update(policies_per_chunk=True), "policies_per_chunk"),
        (lambda m: m.update(num_chunks=4), "num_chunks=4"),
        (lambda m: m.update(max_steps=0), "max_steps"),
        (lambda m: m.update(format_version=2), "format_version 2.*rerun its collector"),
    ):
        meta = json.loads(json.dumps(good))
        change(meta)
        (path / "meta.json").write_text(json.dumps(meta))
        with pytest.raises(ValueError, match=rf"meta\.json.*{match}"):
            TrajectoryStore.load(path)
    meta = {"num_policies": 2, "trajectories_per_policy": 1, "num_chunks": 1}
    TrajectoryStore(tmp_path / "other", meta)
    assert meta == {"num_policies": 2, "trajectories_per_policy": 1, "num_chunks": 1}


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_atomic_writes_get_the_umask_permissions(tmp_path, umask):
    old = os.umask(umask)
    try:
        write_json_atomic(tmp_path / "meta.json", {"a": 1})
        _dataset().save(tmp_path / "curated")
    finally:
        os.umask(old)
    for file in (tmp_path / "meta.json", tmp_path / "curated" / "tensors.pt"):
        assert file.stat().st_mode & 0o777 == 0o666 & ~umask


def test_load_from_file_with_a_missing_or_bad_entry_loads_nothing(tmp_path):
    path = tmp_path / "ckpt"
    trainer, _ = _pgpe_trainer(2, path)
    trainer.train()
    good = trainer.state_dict()
    fresh, fresh_pgpe = _pgpe_trainer(2)
    center = fresh_pgpe.center.detach().clone()
    damaged = tmp_path / "damaged"

    def without(key):
        return lambda state: state.pop(key)

    for change, match in (
        (without("state"), r"missing \['state'\]"),
        (without("collector"), r"missing \['collector'\]"),
        (lambda state: state["state"].pop("_optim_count"), "trainer counters"),
        (lambda state: state["state"].update(collected_frames=-1), "trainer counters"),
        (lambda state: state["collector"].update(generation="2"), "collector state"),
        (lambda state: state["loss_module"].pop("pgpe.stdev"), "loss_module entries"),
        (
            lambda state: state["loss_module"]["pgpe._extra_state"]["center_optimizer"].update(
                param_groups=[]
            ),
            "parameter groups",
        ),
        (lambda state: state["state"]["_last_log"].update(x=float("nan")), "trainer counters"),
        (
            lambda state: state["loss_module"]["pgpe._extra_state"]["center_optimizer"]["state"][
                0
            ].update(step=torch.tensor(float("inf"))),
            "NaN or infinite",
        ),
    ):
        state = {k: copy.deepcopy(v) for k, v in good.items()}
        change(state)
        _write_checkpoint(damaged, state)
        with pytest.raises(ValueError, match=rf"damaged.*{match}"):
            fresh.load_from_file(damaged)
        assert torch.equal(fresh_pgpe.center.detach(), center)
        assert fresh_pgpe.generation == 0 and fresh.collector.generation == 0
        assert fresh.collected_frames == 0
    fresh.load_from_file(path)
    assert fresh_pgpe.generation == 2 and fresh.collected_frames == 160


def test_checkpoint_target_is_checked_cheaply_and_once(tmp_path, monkeypatch):
    path = tmp_path / "ckpt"
    trainer, _ = _pgpe_trainer(1, path)
    trainer.train()
    checks = []
    original = PGPETrainer._looks_like_checkpoint

    def counted(file):
        checks.append(file)
        return original(file)

    monkeypatch.setattr(PGPETrainer, "_looks_like_checkpoint", staticmethod(counted))
    monkeypatch.setattr(
        "torchrl_opc.trainers._checkpoint.safe_torch_load",
        lambda *a, **k: pytest.fail("the checkpoint target was loaded to be checked"),
    )
    again, _ = _pgpe_trainer(2, path)
    assert checks == [path]  # checked once, cheaply, when the trainer was made
    with pytest.raises(ValueError, match="did not resume"):
        again.train()  # a checkpoint it did not resume is not written over
    assert checks == [path]  # and the refusal read nothing more
    other = tmp_path / "weights.pt"
    torch.save({"format": "something else", "w": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="weights.pt.*no 'torchrl_opc.PGPETrainer' record"):
        _pgpe_trainer(1, other)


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


# ---------------------------------------------------------------- 9. caches are never stale


def _tree(root):
    """Relative paths of every file under ``root``."""
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def test_curate_cache_is_fingerprinted(tmp_path):
    from torchrl_opc.pipeline import curate

    work = tmp_path / "work"
    args = dict(num_policies=20, fraction=0.25, score="APC", progress=False)
    first = curate(ENV, work, **args)
    assert (work / "curated_APC.fingerprint.json").is_file()
    again = curate(ENV, work, **args)
    assert again.policy_ids.tolist() == first.policy_ids.tolist()
    for change, field in (
        (dict(fraction=0.5), "fraction: found 0.25, requested 0.5"),
        (dict(num_policies=24), "num_policies: found 20, requested 24"),
        (dict(seed=3), "seed: found 0, requested 3"),
    ):
        with pytest.raises(ValueError, match=f"{field}.*overwrite=True"):
            curate(ENV, work, **{**args, **change})
    with pytest.raises(ValueError, match="env_name: found 'reacher', requested 'mountain_car'"):
        curate("mountain_car", work, **args)
    # overwrite: the dataset is replaced, the (same) store kept, the user's file untouched
    (work / "notes.txt").write_text("mine")
    store_meta = (work / "trajectories" / "meta.json").read_bytes()
    half = curate(ENV, work, **{**args, "fraction": 0.5}, overwrite=True)
    assert len(half.policy_ids) == 10
    assert (work / "trajectories" / "meta.json").read_bytes() == store_meta
    # another population: the store goes too, and the datasets curated from it
    bigger = curate(ENV, work, **{**args, "num_policies": 24}, overwrite=True)
    assert len(bigger.all_scores) == 24
    assert json.loads((work / "trajectories" / "meta.json").read_text())["num_policies"] == 24
    assert (work / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in work.iterdir()) == [
        ".stage.lock",  # the stage folder's lock (one writer at a time)
        "curated_APC",
        "curated_APC.fingerprint.json",
        "notes.txt",
        "trajectories",
    ]
    # a user's file inside the store: overwriting refuses, and removes nothing
    (work / "trajectories" / "mine.txt").write_text("mine")
    before = _tree(work)
    with pytest.raises(ValueError, match=r"mine\.txt.*refusing to remove"):
        curate(ENV, work, **args, overwrite=True)
    assert _tree(work) == before
    assert len(curate(ENV, work, **{**args, "num_policies": 24}).all_scores) == 24


# a compress() of seconds: the action loss, one trajectory per policy, two policies a batch
TINY_COMPRESS = dict(
    loss="action_kl",
    latent_dim=2,
    trajectories_per_policy=1,
    batch_size=2,
    inner_steps=1,
    iterations=2,
    progress=False,
)


def _curated(ids=(0, 2, 3, 5, 6, 7)):
    pop = population(8)
    return CuratedDataset.from_scores(pop, torch.zeros(8), list(ids), "OPC")


def test_compress_cache_is_fingerprinted(tmp_path):
    from torchrl_opc.pipeline import compress

    work = tmp_path / "work"
    args = TINY_COMPRESS
    curated = _curated()
    rng = torch.random.get_rng_state()
    autoencoder, codes = compress(ENV, curated, work, **args)
    assert torch.equal(torch.random.get_rng_state(), rng)  # the global RNG is left alone
    again, again_codes = compress(ENV, curated, work, **args)
    assert torch.equal(again_codes["latent"], codes["latent"])  # reused: same weights
    for change, field in (
        (dict(lr=1e-2), "lr: found 0.001, requested 0.01"),
        (dict(loss="occupancy_kl", k=2), "loss: found 'action_kl', requested 'occupancy_kl'"),
        (dict(batch_size=3), "batch_size: found 2, requested 3"),
        (dict(latent_dim=3), "latent_dim: found 2, requested 3"),
    ):
        with pytest.raises(ValueError, match=f"{field}.*overwrite=True"):
            compress(ENV, curated, work, **{**args, **change})
    with pytest.raises(ValueError, match=r"curated\.params_sha256: found"):
        compress(ENV, _curated((1, 2, 3, 4, 5, 6)), work, **args)
    (work / "notes.txt").write_text("mine")
    retrained, _ = compress(ENV, curated, work, **{**args, "lr": 1e-2}, overwrite=True)
    checkpoint = CompressionTrainer.read_checkpoint(work / "checkpoint.pt")
    assert checkpoint["fingerprint"]["lr"] == [1e-2]
    assert (work / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in work.iterdir()) == [
        ".stage.lock",  # the stage folder's lock (one writer at a time)
        "checkpoint.pt",
        "compression.fingerprint.json",
        "notes.txt",
        "trajectories",
    ]
    # a file of the user's at the checkpoint path is never removed
    (work / "checkpoint.pt").write_text("my notes")
    with pytest.raises(ValueError, match=r"checkpoint\.pt.*refusing to remove"):
        compress(ENV, curated, work, **args, overwrite=True)
    assert (work / "checkpoint.pt").read_text() == "my notes"


def test_optimize_cache_is_fingerprinted(tmp_path, monkeypatch):
    from torchrl_opc import pipeline

    spec = PolicySpec.for_env(ENV)
    decoder = PolicyAutoencoder(spec.num_params, latent_dim=2)
    encoded = torch.rand(6, 2, generator=torch.Generator().manual_seed(0))
    path = tmp_path / "pgpe" / "trainer"
    args = dict(generations=2, popsize=4, warm_start_codes=None, save_trainer_file=path)
    first = pipeline.optimize(ENV, "speed", decoder, encoded, progress=False, **args)
    assert len(first["history"]) == 2
    train = PGPETrainer.train
    monkeypatch.setattr(PGPETrainer, "train", lambda self: pytest.fail("ran again"))
    again = pipeline.optimize(ENV, "speed", decoder, encoded, progress=False, **args)
    assert [h["fitness_mean"] for h in again["history"]] == [
        h["fitness_mean"] for h in first["history"]
    ]
    result_file = path.parent / "trainer.result.pt"  # one flipped bit: refused, not served
    sound = result_file.read_bytes()
    damaged = bytearray(sound)
    damaged[len(damaged) // 2] ^= 0x01
    result_file.write_bytes(bytes(damaged))
    with pytest.raises(ValueError, match=r"trainer\.result\.pt"):
        pipeline.optimize(ENV, "speed", decoder, encoded, progress=False, **args)
    result_file.write_bytes(sound)
    with pytest.raises(ValueError, match="task: found 'speed', requested 'radial'"):
        pipeline.optimize(ENV, "radial", decoder, encoded, progress=False, **args)
    with pytest.raises(ValueError, match=r"encoded\.sha256"):
        pipeline.optimize(ENV, "speed", decoder, encoded + 1, progress=False, **args)
    with pytest.raises(ValueError, match="generations: found 2, requested 3"):
        pipeline.optimize(
            ENV, "speed", decoder, encoded, progress=False, **{**args, "generations": 3}
        )
    monkeypatch.setattr(PGPETrainer, "train", train)
    (path.parent / "notes.txt").write_text("mine")
    other = pipeline.optimize(
        ENV, "radial", decoder, encoded, progress=False, **args, overwrite=True
    )
    assert len(other["history"]) == 2
    assert (path.parent / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in path.parent.iterdir()) == [
        ".stage.lock",  # the stage folder's lock (one writer at a time)
        "notes.txt",
        "trainer",
        "trainer.fingerprint.json",
        "trainer.result.pt",
    ]


def _compression_data(reference):
    from torchrl_opc.data import policy_dataset

    return policy_dataset(population().params, TrajectoryStore.load(reference[0]))


def _compression_trainer(data, loss="occupancy", latent_dim=2, **kwargs):
    from torchrl_opc.objectives import ActionKLLoss, OccupancyKLLoss
    from torchrl_opc.trainers import CompressionTrainer

    spec = PolicySpec.for_env(ENV)
    ae = PolicyAutoencoder.from_dataset(data["params"], latent_dim=latent_dim)
    module = (
        OccupancyKLLoss(
            ae,
            spec,
            k=kwargs.pop("k", 5),
            length_normalized=kwargs.pop("length_normalized", True),
        )
        if loss == "occupancy"
        else ActionKLLoss(ae, spec)
    )
    kwargs = {"batch_size": 2, "inner_steps": 1, "iterations": 2, "progress": False, **kwargs}
    return CompressionTrainer(module, data, **kwargs)


def test_compression_checkpoint_of_another_run_is_refused_before_loading(tmp_path, reference):
    data = _compression_data(reference)
    path = tmp_path / "checkpoint.pt"
    _compression_trainer(data, checkpoint_path=path).train()
    for kwargs, field in (
        (dict(loss="action"), "loss='OccupancyKLLoss' in the checkpoint, loss='ActionKLLoss'"),
        (dict(k=6), r"loss_hyperparameters\.k=5 in the checkpoint, loss_hyperparameters\.k=6"),
        (
            dict(length_normalized=False),
            r"loss_hyperparameters\.length_normalized=True in the checkpoint",
        ),
        (dict(lr=1e-2), r"lr=\[0\.001\] in the checkpoint, lr=\[0\.01\] here"),
        (dict(batch_size=3), "batch_size=2 in the checkpoint, batch_size=3 here"),
        (dict(inner_steps=2), "inner_steps=1 in the checkpoint"),
        (dict(iterations=3), "iterations=2 in the checkpoint"),
        (dict(latent_dim=3), "latent_dim=2 in the checkpoint, latent_dim=3 here"),
        (dict(seed=4), "seed=0 in the checkpoint"),
    ):
        trainer = _compression_trainer(data, checkpoint_path=path, **kwargs)
        weights = {k: v.clone() for k, v in trainer.loss_module.state_dict().items()}
        with pytest.raises(ValueError, match=f"checkpoint.pt.*{field}") as error:
            trainer.train()
        assert "size mismatch" not in str(error.value)
        assert all(torch.equal(v, weights[k]) for k, v in trainer.loss_module.state_dict().items())
        assert trainer.iteration == 0
    other = data[:4].to_tensordict()
    other["params"] = other["params"] + 1
    with pytest.raises(
        ValueError, match="dataset_params_sha256=.*dataset_size=5 in the checkpoint"
    ):
        _compression_trainer(other, checkpoint_path=path).train()


def _loss_input(bad_key=None, where="valid"):
    spec = PolicySpec.for_env(ENV)
    P, n, T = 3, 2, 6
    generator = torch.Generator().manual_seed(0)
    td = {
        "params": PolicyPopulation.uniform(spec, P, generator=generator).params,
        "observation": torch.rand(P, n, T, spec.obs_dim, generator=generator) * 2 - 1,
        "action": torch.rand(P, n, T, spec.action_dim, generator=generator) * 2 - 1,
        MASK_KEY: torch.ones(P, n, T, dtype=torch.bool),
    }
    td[MASK_KEY][:, :, -2:] = False
    if bad_key is not None:
        index = (1, 0, 2) if where == "valid" else (1, 0, T - 1)
        td[bad_key][index if bad_key != "params" else 1] = float("nan")
    from tensordict import TensorDict

    return spec, TensorDict(td, batch_size=[P])


@pytest.mark.parametrize("bad_key", ["params", "observation", "action"])
def test_losses_refuse_non_finite_inputs(bad_key):
    from torchrl_opc.objectives import ActionKLLoss, OccupancyKLLoss

    spec, td = _loss_input(bad_key)
    ae = PolicyAutoencoder(spec.num_params, latent_dim=2)
    with pytest.raises(ValueError, match=f"'{bad_key}' must be finite"):
        OccupancyKLLoss(ae, spec, k=3)(td)
    if bad_key != "action":  # the action loss reads no actions
        with pytest.raises(ValueError, match=f"'{bad_key}' must be finite"):
            ActionKLLoss(ae, spec)(td)
        if bad_key == "observation":  # the [P, B, obs_dim] layout: every state is valid
            flat = td.select("params").clone()
            flat["observation"] = td["observation"][:, 0]
            with pytest.raises(ValueError, match="'observation' must be finite"):
                ActionKLLoss(ae, spec)(flat)
    if bad_key != "params":  # NaN at a padded step is never read
        spec, td = _loss_input(bad_key, where="padded")
        assert torch.isfinite(OccupancyKLLoss(ae, spec, k=3)(td)["loss_occupancy_kl"])
        assert torch.isfinite(ActionKLLoss(ae, spec)(td)["loss_action_kl"])


def test_non_finite_loss_stops_training_and_keeps_the_checkpoint(tmp_path, reference):
    data = _compression_data(reference)
    path = tmp_path / "checkpoint.pt"
    trainer = _compression_trainer(data, iterations=5, checkpoint_path=path, checkpoint_interval=2)
    forward = trainer.loss_module.forward

    def nan_at_iteration_3(td):
        out = forward(td)
        if trainer.iteration == 2:
            out["loss_occupancy_kl"] = out["loss_occupancy_kl"] * float("nan")
        return out

    trainer.loss_module.forward = nan_at_iteration_3
    with pytest.raises(
        RuntimeError, match=r"iteration 3 of 5.*loss is not finite.*of iteration 2, is kept"
    ):
        trainer.train()
    saved = path.read_bytes()
    assert CompressionTrainer.read_checkpoint(path)["iteration"] == 2
    assert trainer.iteration == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]
    # a gradient step that makes a weight non-finite stops it too; still nothing saved
    resumed = _compression_trainer(data, iterations=5, checkpoint_path=path, checkpoint_interval=2)
    step = resumed.optimizer.step

    def poisoned_step(*args, **kwargs):
        step(*args, **kwargs)
        with torch.no_grad():
            next(resumed.loss_module.parameters()).fill_(float("inf"))

    resumed.optimizer.step = poisoned_step
    with pytest.raises(
        RuntimeError, match=r"iteration 3 of 5.*non-finite.*of iteration 2, is kept"
    ):
        resumed.train()
    assert path.read_bytes() == saved


@pytest.mark.parametrize(
    "coverage", [1e-300, 1e-17, 0.0, 1.0, 1.5, -0.5, float("nan"), float("inf"), "0.9", True, 1]
)
@pytest.mark.parametrize("iterations", [None, 3])
def test_bad_coverage_is_refused(coverage, iterations, reference):
    data = _compression_data(reference)
    with pytest.raises(ValueError, match="coverage must be a float probability"):
        _compression_trainer(data, coverage=coverage, iterations=iterations)


def test_policy_dataset_checks_the_population(reference):
    from torchrl_opc.data import policy_dataset

    store = TrajectoryStore.load(reference[0])
    params = population().params
    assert policy_dataset(params, store).batch_size == torch.Size([5])
    with pytest.raises(
        ValueError, match="another population, or the same policies in another order"
    ):
        policy_dataset(params.flip(0), store)
    with pytest.raises(ValueError, match="not the policies"):
        policy_dataset(population(seed=1).params, store)
    with pytest.raises(ValueError, match="collected with 5 policies, got params of 4"):
        policy_dataset(params[:4], store)
    with pytest.raises(ValueError, match=f"num_params={params.shape[1]}"):
        policy_dataset(params[:, :-1], store)


def test_pipeline_checks_arguments_before_collecting(tmp_path, monkeypatch):
    from torchrl_opc import pipeline

    def never(*args, **kwargs):
        pytest.fail("an expensive step ran before the arguments were checked")

    monkeypatch.setattr(PolicyPopulationCollector, "collect", never)
    monkeypatch.setattr(pipeline, "latent_warm_start", never)
    monkeypatch.setattr(pipeline, "PGPETrainer", type("Never", (), {"__init__": never}))
    work = tmp_path / "work"
    for kwargs, match in (
        (dict(score="novelty"), "score must be 'OPC' or 'APC'"),
        (dict(fraction=0.0), "fraction must be in"),
        (dict(fraction=float("nan")), "fraction must be a finite"),
        (dict(stride=0), "stride must be a positive int"),
        (dict(seed=-1), "seed must be an int"),
        (dict(num_policies=0), "num_policies must be a positive int"),
    ):
        with pytest.raises(ValueError, match=match):
            pipeline.curate(ENV, work, progress=False, **kwargs)
    with pytest.raises(ValueError, match="Unknown env name"):
        pipeline.curate("pendulum", work, progress=False)
    curated = _curated()
    for kwargs, match in (
        (dict(loss="mse"), "loss must be 'occupancy_kl' or 'action_kl'"),
        (dict(latent_dim=0), "latent_dim must be a positive int"),
        (dict(lr=float("inf")), "lr must be a finite"),
        (dict(action_std="wide"), "action_std must be one of"),
        (dict(batch_size=7), "batch_size must not exceed the curated dataset's 6"),
        (dict(seed="0"), "seed must be an int"),
    ):
        with pytest.raises(ValueError, match=match):
            pipeline.compress(ENV, curated, work, progress=False, **kwargs)
    for name in ("self_normalized", "length_normalized"):
        with pytest.raises(TypeError, match=f"{name} must be a bool, got int"):
            pipeline.compress(ENV, curated, work, progress=False, **{name: 1})
    with pytest.raises(ValueError, match="curated on another env"):
        pipeline.compress("mountain_car", curated, work, progress=False)
    a_file = tmp_path / "a_file"
    a_file.write_text("data")
    with pytest.raises(ValueError, match="is a file"):
        pipeline.curate(ENV, a_file, progress=False)
    assert a_file.read_text() == "data"
    decoder, codes = nn_identity(), torch.zeros(4, PolicySpec.for_env(ENV).num_params)
    for task, kwargs, match in (
        ("flying", {}, "Unknown task 'flying'"),
        ("speed", dict(popsize=3), "popsize must be even"),
        ("speed", dict(center_lr=-1.0), "center_lr"),
        ("speed", dict(seed=2**63 - 1), r"seed \+ generations"),
    ):
        with pytest.raises(ValueError, match=match):
            pipeline.optimize(ENV, task, decoder, codes, progress=False, **kwargs)
    with pytest.raises(ValueError, match="Unknown task 'flying'"):
        pipeline.check_pipeline(ENV, "flying", curation={"num_policies": 10})
    with pytest.raises(ValueError, match="loss must be"):
        pipeline.check_pipeline(ENV, "speed", compression={"loss": "mse"})
    assert not work.exists()  # nothing was written


def nn_identity():
    return torch.nn.Identity()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(obs_low=(float("nan"),), obs_high=(1.0,)), "obs_low must hold finite"),
        (dict(obs_low=(0.0,), obs_high=(float("inf"),)), "obs_high must hold finite"),
        (dict(obs_low=(), obs_high=()), "obs_low must be a non-empty"),
        (dict(action_dim=1.5), "action_dim must be a positive int"),
        (dict(action_dim=0), "action_dim must be a positive int"),
        (dict(hidden=()), "hidden must be a non-empty"),
        (dict(log_std_min=3.0, log_std_max=2.0), "log_std_min must be below"),
        (dict(log_std_max=float("nan")), "log_std_max must be finite"),
    ],
)
def test_policy_spec_refuses_bad_fields(kwargs, match) -> None:
    fields = {"obs_low": (0.0,), "obs_high": (1.0,), "action_dim": 1, **kwargs}
    with pytest.raises(ValueError, match=match):
        PolicySpec(**fields)


def test_empty_population_is_refused() -> None:
    spec = PolicySpec.for_env(ENV)
    with pytest.raises(ValueError, match=r"M >= 1"):
        PolicyPopulation(spec, torch.zeros(0, spec.num_params))
    with pytest.raises(ValueError, match="num_policies"):
        PolicyPopulation.uniform(spec, 0)


def test_a_mini_batch_too_big_for_memory_is_refused_before_allocating(monkeypatch) -> None:
    from tensordict import TensorDict

    from torchrl_opc.objectives import OccupancyKLLoss, occupancy_kl

    spec = PolicySpec.for_env(ENV)
    params = population(3).params
    steps = torch.zeros(3, 1, 4, spec.obs_dim)
    td = TensorDict(
        params=params,
        observation=steps,
        action=torch.zeros(3, 1, 4, spec.action_dim),
        collector={"mask": torch.ones(3, 1, 4, dtype=torch.bool)},
        batch_size=[3],
    )
    loss = OccupancyKLLoss(PolicyAutoencoder(spec.num_params, 2), spec, k=2)
    monkeypatch.setattr(occupancy_kl, "available_memory", lambda device: 1000)
    with pytest.raises(MemoryError, match="lower batch_size"):
        loss(td)
    monkeypatch.setattr(occupancy_kl, "available_memory", lambda device: None)  # unknown: no check
    assert torch.isfinite(loss(td)["loss_occupancy_kl"])


def test_a_stage_folder_has_one_writer(tmp_path):
    """A second process on a stage's folder is refused at once, naming the folder."""
    from torchrl_opc import pipeline, stage_cache

    work = tmp_path / "curation"
    work.mkdir()
    args = dict(num_policies=20, fraction=0.25, score="APC", progress=False)
    with DirectoryLock(work, "curating", stage_cache.STAGE_LOCK):  # another writer holds it
        with pytest.raises(RuntimeError, match=str(work)):
            pipeline.curate(ENV, work, **args)
    curated = pipeline.curate(ENV, work, **args)  # free again: it runs
    assert len(curated.policy_ids) == 5
    spec = PolicySpec.for_env(ENV)
    path = tmp_path / "pgpe" / "trainer"
    path.parent.mkdir()
    with DirectoryLock(path.parent, "optimizing", stage_cache.STAGE_LOCK):
        with pytest.raises(RuntimeError, match=str(path.parent)):
            pipeline.optimize(
                ENV,
                "speed",
                PolicyAutoencoder(spec.num_params, latent_dim=2),
                torch.rand(6, 2),
                generations=1,
                popsize=4,
                warm_start_codes=None,
                save_trainer_file=path,
                progress=False,
            )


def test_a_store_damaged_before_training_is_refused(tmp_path):
    """compress() and curate() verify their trajectory store (once per process) before use."""
    from torchrl_opc import pipeline
    from torchrl_opc.data import trajectory_store

    work = tmp_path / "work"
    args = {**TINY_COMPRESS, "iterations": 1}
    pipeline.compress(ENV, _curated(), work, **args)
    memmap = next((work / "trajectories" / "storage").rglob("observation*.memmap"))
    data = bytearray(memmap.read_bytes())
    data[len(data) // 2] ^= 0x01  # one flipped bit after the collection
    memmap.write_bytes(bytes(data))
    trajectory_store._VERIFIED.clear()  # as a new process would start
    with pytest.raises(ValueError, match=re.escape(memmap.name)):
        pipeline.compress(ENV, _curated(), work, **args)
    with pytest.raises(ValueError, match="dataset_trajectories_sha256=.* in the checkpoint"):
        # the opt-out skips the store's check; the checkpoint's fingerprint sees the change
        pipeline.compress(ENV, _curated(), work, **args, verify_store=False)
    curation = tmp_path / "curation"
    curate_args = dict(num_policies=20, fraction=0.25, score="APC", progress=False)
    pipeline.curate(ENV, curation, **curate_args)
    memmap = next((curation / "trajectories" / "storage").rglob("observation*.memmap"))
    data = bytearray(memmap.read_bytes())
    data[len(data) // 2] ^= 0x01
    memmap.write_bytes(bytes(data))
    trajectory_store._VERIFIED.clear()
    with pytest.raises(ValueError, match=re.escape(memmap.name)):  # scoring the other score
        pipeline.curate(ENV, curation, **{**curate_args, "score": "OPC"})


# ---------------------------------------------------------------- the poor items (issue 22)


def test_deeply_nested_meta_json_is_refused_naming_the_file(tmp_path, reference):
    import shutil

    store = tmp_path / "store"
    shutil.copytree(reference[0], store)
    (store / "meta.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=re.escape(str(store / "meta.json")) + ".*not valid JSON"):
        TrajectoryStore.load(store)


def _optimize_with(**kwargs):
    """``optimize`` of a tiny decoder on hopper (its policies are the largest), nothing saved."""
    from torchrl_opc.pipeline import optimize

    spec = PolicySpec.for_env("hopper")
    decoder = PolicyAutoencoder(spec.num_params, 2).decoder
    return optimize("hopper", "standard", decoder, torch.zeros(4, 2), progress=False, **kwargs)


@pytest.mark.parametrize(
    "request_of, argument",
    [
        (lambda: PolicyPopulation.uniform(PolicySpec.for_env(ENV), 10**12), "num_policies"),
        (lambda: make_env("mountain_car", num_envs=10**12), "num_envs"),
        (lambda: PGPE(10**12, 8), "dim"),
        (lambda: PGPE(3, 10**12), "popsize"),
        (lambda: _optimize_with(warm_start_codes=10**8), "warm_start_codes"),  # grew past 15 GB
        (lambda: _optimize_with(popsize=10**8), "popsize"),
        (
            lambda: PolicyPopulationCollector(
                ENV, population(), trajectories_per_policy=10**12, storage_dir="unused"
            ),
            "trajectories_per_policy",
        ),
    ],
)
def test_requests_larger_than_memory_are_refused_before_allocating(request_of, argument):
    with pytest.raises(ValueError, match=f"^{argument}=.* GiB are available: lower {argument}"):
        request_of()


def test_non_finite_policies_and_scores_are_refused(tmp_path):
    spec = PolicySpec.for_env(ENV)
    params = population(4).params.clone()
    params[1, 3] = float("nan")
    nan_population = PolicyPopulation(spec, params)
    with pytest.raises(ValueError, match=r"the policies \[1\] have NaN or infinite"):
        collector(tmp_path / "store", nan_population)
    assert not (tmp_path / "store").exists()
    with pytest.raises(ValueError, match=r"the policies \[1\] have NaN"):
        CuratedDataset.from_scores(nan_population, torch.zeros(4), [0, 1], "OPC")
    kept = CuratedDataset.from_scores(nan_population, torch.zeros(4), [0, 2], "OPC")
    assert kept.policy_ids.tolist() == [0, 2]  # the NaN policy is not kept: no problem
    scores = torch.tensor([0.0, float("nan"), 1.0, 2.0])
    with pytest.raises(ValueError, match=r"scores must not be NaN, got NaN for policies \[1\]"):
        CuratedDataset.from_scores(population(4), scores, [0, 2], "OPC")

    class NaNDecoder(torch.nn.Module):
        def forward(self, codes):
            return torch.full((len(codes), spec.num_params), float("nan"))

    with pytest.raises(ValueError, match="the decoder gave NaN or infinite parameters for 2 of 2"):
        LatentDecoderActor(NaNDecoder(), spec, torch.zeros(2, 2))


def _one_chunk_then_stop(path):
    """A collection killed after its first chunk: the store holds 1 of its 3 chunks."""
    first = collector(path, policies_per_chunk=2)
    next(iter(first))
    assert TrajectoryStore.load(path).num_complete_chunks == 1


def test_a_resumed_collection_verifies_what_was_committed(tmp_path):
    from torchrl_opc.data import trajectory_store

    path = tmp_path / "store"
    _one_chunk_then_stop(path)
    memmap = next((path / "storage").rglob("observation*.memmap"))
    data = bytearray(memmap.read_bytes())
    data[len(data) // 2] ^= 0x01
    memmap.write_bytes(bytes(data))
    trajectory_store._VERIFIED.clear()  # as a new process would start
    with pytest.raises(ValueError, match=re.escape(memmap.name) + ".*SHA-256 mismatch"):
        collector(path, policies_per_chunk=2).collect()


def test_a_store_never_writes_through_a_link_out_of_it(tmp_path):
    path = tmp_path / "store"
    _one_chunk_then_stop(path)
    memmap = next((path / "storage").rglob("observation*.memmap"))
    outside = tmp_path / "outside.bin"
    outside.write_bytes(memmap.read_bytes())
    memmap.unlink()
    memmap.symlink_to(outside)
    before = outside.read_bytes()
    with pytest.raises(ValueError, match="symbolic link .*outside the trajectory store"):
        collector(path, policies_per_chunk=2).collect()
    assert outside.read_bytes() == before  # not truncated, not rewritten


def test_overwrite_refuses_a_stage_folder_holding_links(tmp_path):
    from torchrl_opc import stage_cache

    path = tmp_path / "store"
    _one_chunk_then_stop(path)
    elsewhere = tmp_path / "elsewhere"
    (path / "storage").rename(elsewhere)
    (path / "storage").symlink_to(elsewhere, target_is_directory=True)
    before = file_states(tmp_path)
    with pytest.raises(ValueError, match=r"holds symbolic links \(\['storage'\]\)"):
        stage_cache.store_removal(path)
    assert file_states(tmp_path) == before and (path / "meta.json").is_file()


def test_a_pgpe_checkpoint_is_not_overwritten_by_a_run_that_did_not_resume_it(tmp_path):
    path = tmp_path / "pgpe.pt"
    _pgpe_trainer(1, path)[0].train()
    before = path.read_bytes()
    fresh, _ = _pgpe_trainer(2, path)
    with pytest.raises(ValueError, match="did not resume .*call load_from_file"):
        fresh.train()
    assert path.read_bytes() == before
    resumed, _ = _pgpe_trainer(2, path)
    resumed.load_from_file(path)
    resumed.train()  # resumed: its checkpoints replace the one it read
    assert path.read_bytes() != before


def test_compression_checkpoint_of_other_trajectories_is_refused(tmp_path, reference):
    from torchrl_opc.trainers.compression import TRAJECTORIES_FIELD

    data = _compression_data(reference)
    path = tmp_path / "checkpoint.pt"
    _compression_trainer(data, checkpoint_path=path).train()
    other = data.clone()
    other["observation"] = other["observation"] + 1  # the same policies, other trajectories
    with pytest.raises(ValueError, match=f"{TRAJECTORIES_FIELD}=.* in the checkpoint"):
        _compression_trainer(other, checkpoint_path=path).train()
    trainer = _compression_trainer(other)  # an older checkpoint, without the field
    state = CompressionTrainer.read_checkpoint(path)
    del state["fingerprint"][TRAJECTORIES_FIELD]
    with pytest.warns(UserWarning, match="does not record which trajectories"):
        trainer.load_state_dict(state)
