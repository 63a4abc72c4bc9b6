"""Run records: what the experiments' tables are rebuilt from carry a digest, checked on read."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from torchrl_opc._results import RECORD_DIGEST, RunRecords, read_record, record_digest

RESULTS = Path(__file__).resolve().parents[1] / "sota-implementations"


def test_a_record_reads_back_and_an_edit_is_refused_naming_the_file(tmp_path) -> None:
    records = RunRecords(tmp_path, "hopper", "Q2")
    records.write("runs", "a", {"yardstick": {"kl_forward": 1.25}, "seed": 3})
    path = records.path("runs", "a")
    text = path.read_text()
    assert text.count("\n") > 5  # indented, one value a line: diffs well in git
    record = records.read("runs", "a")
    assert record["yardstick"]["kl_forward"] == 1.25 and record["made_with"]["commit"]
    assert record[RECORD_DIGEST] == record_digest(record)
    assert [r["seed"] for r in records.read_all("runs")] == [3]
    path.write_text(text.replace("1.25", "0.25"))  # an edited number
    with pytest.raises(ValueError, match=rf"{path}.*does not match its 'sha256'.*edited"):
        records.read("runs", "a")
    with pytest.raises(ValueError, match="does not match"):
        list(records.read_all("runs"))
    edited = json.loads(text)
    del edited[RECORD_DIGEST]
    path.write_text(json.dumps(edited))
    with pytest.raises(ValueError, match=rf"{path}.*has no 'sha256'"):
        read_record(path, "a Q2 runs record")
    reindented = json.loads(text)
    path.write_text(json.dumps(reindented, indent=4))  # the format does not matter
    assert read_record(path, "a Q2 runs record") == reindented


def test_every_committed_record_matches_its_digest() -> None:
    paths = sorted(RESULTS.glob("*/results/**/*.json"))  # records are the only JSON there
    assert len(paths) > 1000  # Q2's and Q3's records at least
    for path in paths:
        read_record(path, "a committed record")
