"""The paper's experiments run end to end on tiny configs (as TorchRL tests its sota scripts)."""

import pytest

TINY_CURATION = [
    "population.num_policies=200",
    "opc.reference=40",
    "opc.num_particles=16",
    "apc.num_states=20",
    "apc.k=3",
]


def tiny_curation(run_python, env: str, tmp_path):
    """Q1 on 200 policies of ``env``; returns its work dir (the curated datasets)."""
    work = tmp_path / "curation"
    run_python(
        "sota-implementations/curation/curation.py",
        f"envs=[{env}]",
        *TINY_CURATION,
        f"paths.work_dir={work}",
        f"paths.results_dir={tmp_path / 'q1'}",
    )
    return work


@pytest.mark.parametrize("envs", ["[mountain_car]", "[reacher,hopper]"])
def test_curation_tiny(tmp_path, envs, run_python):
    overrides = [
        f"envs={envs}",
        *TINY_CURATION,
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


def test_compression_tiny(tmp_path, run_python):
    curation = tiny_curation(run_python, "reacher", tmp_path)
    overrides = [
        "envs=[reacher]",
        "collector.trajectories_per_policy=2",
        "train.k=5",
        "train.inner_steps=2",
        "+train.iterations_per_env.reacher=6",
        "train.log_interval=3",
        "grid.size=4",
        "grid.trajectories_per_cell=1",
        f"paths.curation_dir={curation}",
        f"paths.work_dir={tmp_path / 'work'}",
        f"paths.results_dir={tmp_path / 'results'}",
    ]
    stdout = run_python("sota-implementations/compression/compression.py", *overrides)
    results = tmp_path / "results"
    assert (results / "q2_reacher.png").stat().st_size > 10_000
    table = (results / "q2_table.md").read_text()
    for combo in ("| APC | action_kl |", "| OPC | occupancy_kl |", "| APC | occupancy_kl |"):
        assert table.count(combo) == 4  # one row per reacher task
    assert stdout.count("6 iterations x 2 steps") == 4
    logged = tmp_path / "work" / "reacher" / "OPC_occupancy_kl" / "logs" / "OPC_occupancy_kl"
    assert (logged / "scalars" / "loss_occupancy_kl.csv").read_text().startswith("3,")
    # a rerun reads the cached grids instead of training again
    again = run_python("sota-implementations/compression/compression.py", *overrides)
    assert "iterations x" not in again


def test_pipeline_tiny_reaches_the_goal(tmp_path, run_python):
    """Curate, compress, warm start + PGPE on mountain_car: PGPE keeps reaching the goal."""
    import torch

    overrides = [
        "curation.num_policies=1000",
        "compression.trajectories_per_policy=2",
        "compression.iterations=40",
        "optimisation.generations=10",
        "optimisation.warm_start_codes=16",
        f"paths.work_dir={tmp_path / 'work'}",
        f"paths.results_dir={tmp_path / 'results'}",
    ]
    stdout = run_python("sota-implementations/pipeline/pipeline.py", *overrides)
    assert "[1/3 curation] kept 50" in stdout and "[2/3 compression]" in stdout
    assert "[3/3 optimisation] 10 generations" in stdout
    assert (tmp_path / "results" / "pipeline_mountain_car_standard.png").stat().st_size > 10_000
    result = torch.load(tmp_path / "work" / "pgpe_standard" / "result.pt", weights_only=False)
    history = result["history"]
    assert len(history) == 10
    # the standard task pays +100 at the goal, minus the action cost: > 80 means every
    # solution of the generation reached it
    assert history[-1]["fitness_mean"] > 80
    assert history[-1]["env_steps"] > result["warm_start_steps"] > 0
    again = run_python("sota-implementations/pipeline/pipeline.py", *overrides)
    assert "[3/3 optimisation] 10 generations" in again  # resumed from the saved result


def test_optimisation_tiny(tmp_path, run_python):
    """Q3 on the latent spaces of a tiny Q2 run: every method runs and lands in the table."""
    curation, compression = tiny_curation(run_python, "mountain_car", tmp_path), tmp_path / "comp"
    run_python(
        "sota-implementations/compression/compression.py",
        "envs=[mountain_car]",
        "collector.trajectories_per_policy=2",
        "train.k=5",
        "train.inner_steps=1",
        "+train.iterations_per_env.mountain_car=3",
        "grid.size=2",
        "grid.trajectories_per_cell=1",
        f"paths.curation_dir={curation}",
        f"paths.work_dir={compression}",
        f"paths.results_dir={tmp_path / 'q2'}",
    )
    overrides = [
        "seeds=[0]",
        "pgpe.generations_per_env.mountain_car=2",
        "warm_start.codes=4",
        "baselines.total_frames=64",
        "baselines.init_random_frames=32",
        "baselines.batch_size=16",
        "baselines.eval_interval=1",
        f"paths.curation_dir={curation}",
        f"paths.compression_dir={compression}",
        f"paths.work_dir={tmp_path / 'work'}",
        f"paths.results_dir={tmp_path / 'results'}",
    ]
    stdout = run_python("sota-implementations/optimisation/optimisation.py", *overrides)
    table = (tmp_path / "results" / "q3_mountain_car.md").read_text()
    for method in ("WS-O-PGPE", "O-PGPE", "A-PGPE", "P-PGPE", "sac", "td3", "ddpg"):
        assert f"| standard | {method} | 1 |" in table
        assert f"{method} seed 0: final return" in stdout
    assert (tmp_path / "results" / "q3_mountain_car_standard.png").stat().st_size > 10_000
    again = run_python("sota-implementations/optimisation/optimisation.py", *overrides)
    assert "seed 0: final return" not in again  # every run is cached
    more_seeds = ["seeds=[0,1]" if o == "seeds=[0]" else o for o in overrides]
    report = run_python(
        "sota-implementations/optimisation/optimisation.py", *more_seeds, "report_only=true"
    )
    assert "seed 1:" not in report and "| standard | sac | 1 |" in report  # nothing new ran
