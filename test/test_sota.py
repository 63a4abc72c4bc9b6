"""The paper's experiments run end to end on tiny configs (as TorchRL tests its sota scripts)."""

import pytest


@pytest.mark.parametrize("envs", ["[mountain_car]", "[reacher,hopper]"])
def test_curation_tiny(tmp_path, envs, run_python):
    overrides = [
        f"envs={envs}",
        "population.num_policies=200",
        "opc.reference=40",
        "opc.num_particles=16",
        "apc.num_states=20",
        "apc.k=3",
        f"paths.work_dir={tmp_path / 'work'}",
        f"paths.results_dir={tmp_path / 'results'}",
    ]
    stdout = run_python("sota-implementations/curation/curation.py", *overrides)
    results = tmp_path / "results"
    table = (results / "q1_table.md").read_text()
    for env in envs.strip("[]").split(","):
        assert (results / f"q1_{env}.png").stat().st_size > 10_000
        assert env in table
    assert "OPC top-1% kept" in table
    assert "OPC scores (" in stdout and "APC scores (" in stdout
    # a rerun resumes from the cached store and scores instead of recomputing
    again = run_python("sota-implementations/curation/curation.py", *overrides)
    assert "scores (" not in again
