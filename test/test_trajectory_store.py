"""Tests of TrajectoryStore's own checks: the layout checksum of meta.json, trajectory ids."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.data import TRAJECTORY_KEY, TrajectoryStore
from torchrl_opc.modules import PolicyPopulation, PolicySpec

ENV = "reacher"
KWARGS = dict(trajectories_per_policy=2, policies_per_chunk=2, seed=1, progress=False)


def _collect(path):
    population = PolicyPopulation.uniform(
        PolicySpec.for_env(ENV), 5, generator=torch.Generator().manual_seed(0)
    )
    return PolicyPopulationCollector(ENV, population, storage_dir=path, **KWARGS).collect()


def _edit_meta(path, change):
    meta = json.loads((path / "meta.json").read_text())
    change(meta)
    (path / "meta.json").write_text(json.dumps(meta))


def _entry(meta, key):
    return next(entry for entry in meta["storage"]["keys"] if entry["key"] == key)


@pytest.fixture(scope="module")
def sound(tmp_path_factory):
    """A complete store, its meta.json and its trajectories."""
    path = tmp_path_factory.mktemp("sound") / "store"
    store = _collect(path)
    return path, (path / "meta.json").read_text(), store.trajectories().clone()


def _copy(sound, tmp_path):
    """A copy of the sound store (files only) in ``tmp_path / "store"``."""
    source, _, _ = sound
    target = tmp_path / "store"
    for file in source.rglob("*"):
        if file.is_file():
            (target / file.relative_to(source)).parent.mkdir(parents=True, exist_ok=True)
            (target / file.relative_to(source)).write_bytes(file.read_bytes())
    return target


# ---------------------------------------------------------------- the layout of meta.json


@pytest.mark.parametrize(
    "change",
    [
        # the same bytes per row, read as other numbers
        lambda m: _entry(m, ["action"]).update(dtype="int32"),
        # the same bytes per row, read as twice as many half floats
        lambda m: _entry(m, ["observation"]).update(dtype="float16", shape=[12]),
        # the padded length the views are built with
        lambda m: m.update(max_steps=m["max_steps"] * 2),
    ],
    ids=["action-int32", "observation-float16x12", "max_steps"],
)
def test_an_edited_layout_is_refused_at_load(sound, tmp_path, change):
    path = _copy(sound, tmp_path)
    _edit_meta(path, change)
    for verify in (False, True):  # refused cheaply (no data read), and by verify
        with pytest.raises(ValueError, match=r"meta\.json.* layout .*rerun its collector"):
            TrajectoryStore.load(path, verify=verify)


def test_verify_checks_the_layout_of_the_store_in_memory(sound, tmp_path):
    store = TrajectoryStore.load(_copy(sound, tmp_path))
    store.verify()
    _entry(store.meta, ["action"]).update(dtype="int32")
    with pytest.raises(ValueError, match=r"meta\.json.* layout "):
        store.verify()


def test_a_malformed_layout_checksum_is_refused(sound, tmp_path):
    path = _copy(sound, tmp_path)
    _edit_meta(path, lambda m: m["chunks"][1].update(layout_sha256=5))
    with pytest.raises(ValueError, match=r"meta\.json.*no valid record of chunk 1"):
        TrajectoryStore.load(path)


def test_every_chunk_records_the_layout_checksum(sound):
    _, text, _ = sound
    records = json.loads(text)["chunks"]
    assert len(records) == 3
    for record in records:
        assert len(record["layout_sha256"]) == 64
    assert len({record["layout_sha256"] for record in records}) == 3  # a chunk's own steps


INT32 = lambda m: _entry(m, ["action"]).update(dtype="int32")  # noqa: E731


@pytest.mark.parametrize(
    "chunks, first, misspell, edit",
    [
        ([0, 1, 2], 0, False, INT32),
        ([0, 1, 2], 0, True, INT32),
        ([1], 1, False, None),
        ([0, 1, 2], 0, False, lambda m: m.update(env_name="hopper", max_steps=7)),
    ],
    ids=["deleted-and-int32", "misspelled-and-int32", "one-deleted", "deleted-and-env"],
)
def test_a_missing_layout_checksum_is_damage(sound, tmp_path, chunks, first, misspell, edit):
    """Deleted (or misspelled) checksums with an edited dtype were served by verify=True (and
    with an edited env or max_steps failed deep in an IndexError): refused, naming meta.json
    and the first chunk without one, with or without verify."""
    path = _copy(sound, tmp_path)

    def strip(meta):
        for chunk in chunks:
            value = meta["chunks"][chunk].pop("layout_sha256")
            if misspell:
                meta["chunks"][chunk]["layout_sha265"] = value
        if edit is not None:
            edit(meta)

    _edit_meta(path, strip)
    for verify in (False, True):
        with pytest.raises(
            ValueError, match=rf"meta\.json.* no 'layout_sha256' in the record of chunk {first}"
        ):
            TrajectoryStore.load(path, verify=verify)


# ---------------------------------------------------------------- trajectory ids


def _guard_bincount(monkeypatch):
    """Fail the test instead of letting ``torch.bincount`` allocate for damaged ids."""
    bincount = torch.bincount

    def guarded(ids, *args, **kwargs):
        assert len(ids) == 0 or 0 <= int(ids.min()) and int(ids.max()) < 10**6, "bincount ran"
        return bincount(ids, *args, **kwargs)

    monkeypatch.setattr(torch, "bincount", guarded)


@pytest.mark.parametrize("value", [2**40, -(2**62), -1, 10], ids=["high-bit", "sign", "-1", "10"])
def test_out_of_range_trajectory_ids_are_refused_before_counting(
    sound, tmp_path, monkeypatch, value
):
    path = _copy(sound, tmp_path)
    ids_file = path / "storage" / "collector" / "traj_ids.memmap"
    ids = np.fromfile(ids_file, dtype=np.int64)
    ids[len(ids) // 2] = value  # 10 trajectories were collected: 10 is out of range too
    ids.tofile(ids_file)
    _guard_bincount(monkeypatch)
    with pytest.raises(ValueError, match=r"traj_ids\.memmap.*trajectory ids in \[0, 10\)"):
        TrajectoryStore.load(path)


@pytest.mark.parametrize("value", [2**40, -1])
def test_write_chunk_refuses_out_of_range_ids_before_counting(sound, tmp_path, monkeypatch, value):
    path = _copy(sound, tmp_path)
    steps = TrajectoryStore.load(path).steps().clone()
    chunk_0 = steps[steps[TRAJECTORY_KEY] < 4]
    chunk_0[TRAJECTORY_KEY][-1] = value
    fresh = TrajectoryStore(
        tmp_path / "fresh", json.loads(sound[1]) | {"chunks": [], "storage": None}
    )
    _guard_bincount(monkeypatch)
    with pytest.raises(ValueError, match=r"chunk 0 holds trajectories \[0, 4\)"):
        fresh.write_chunk(0, chunk_0)
