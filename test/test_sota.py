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


def _digests(folder) -> dict:
    import hashlib

    files = (path for path in folder.rglob("*") if path.is_file())
    return {str(path): hashlib.sha256(path.read_bytes()).hexdigest() for path in files}


def _committed(experiment: str):
    from pathlib import Path

    return Path(__file__).resolve().parents[1] / "sota-implementations" / experiment / "results"


def as_written(path, record: dict) -> None:
    """Write ``record`` to ``path`` with its digest, as a run would have (records refuse edits)."""
    from torchrl_opc._io import write_json_atomic
    from torchrl_opc._results import RECORD_DIGEST, record_digest

    body = {key: value for key, value in record.items() if key != RECORD_DIGEST}
    write_json_atomic(path, {**body, RECORD_DIGEST: record_digest(body)})


def being_collected(store):
    """The writer lock of the trajectory store folder ``store`` (made), as another process
    collecting it holds it."""
    from torchrl_opc._io import DirectoryLock
    from torchrl_opc.data.trajectory_store import LOCK_FILE

    store.mkdir(parents=True)
    return DirectoryLock(store, "collecting in another process", LOCK_FILE)


def assert_committable(records, experiment: str) -> None:
    """Every record a trial wrote under ``records`` would be tracked by git at its committed
    place: a .gitignore pattern once hid Q2's run records (a bare ``runs/`` matched their
    ``records/<env>/runs/`` folder), and they were lost with the machine."""
    import shutil
    import subprocess

    committed = _committed(experiment) / "records"
    root = committed.parents[3]
    if shutil.which("git") is None or not (root / ".git").exists():
        pytest.skip("not a git checkout")
    written = sorted(records.rglob("*.json"))
    assert written
    places = [str(committed / p.relative_to(records)) for p in written]
    ignored = subprocess.run(
        ["git", "check-ignore", "--no-index", *places], cwd=root, capture_output=True, text=True
    )
    assert ignored.returncode == 1, f"git ignores committed records: {ignored.stdout}"


def test_curation_readme_example_leaves_the_committed_results(tmp_path, run_python):
    """The curation README's small command writes beside its work dir, saying its scale."""
    before = _digests(_committed("curation"))
    run_python(
        "sota-implementations/curation/curation.py",
        "envs=[reacher]",
        "population.num_policies=2000",
        f"paths.work_dir={tmp_path / 'work'}",  # the README's runs/curation_reacher_2000
    )
    assert _digests(_committed("curation")) == before
    table = (tmp_path / "work" / "results" / "q1_table.md").read_text()
    assert table.startswith("Made at: policies per env {'reacher': 2000}")
    assert (tmp_path / "work" / "results" / "q1_reacher.png").is_file()
    assert not (tmp_path / "work" / "hydra").exists()  # Hydra makes no folder of its own


@pytest.mark.parametrize("envs", ["[mountain_car]", "[reacher,hopper]"])
def test_curation_tiny(tmp_path, envs, run_python, refused_python):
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
    script = "sota-implementations/curation/curation.py"
    again = run_python(script, *overrides)
    assert "scores (" not in again and "OPC dataset loaded" in again
    if envs != "[mountain_car]":
        return
    # Q1 reused its datasets whatever the settings (a 10 % rerun kept the 5 % set): each is
    # the pipeline's stage, fingerprinted, so other settings are refused, naming them
    for changed, field in (
        ("curation.fraction=0.1", "fraction"),
        ("opc.num_components=2", "num_components"),
        ("apc.k=5", "k"),
    ):
        assert field in refused_python(script, *overrides, changed), changed
    replaced = run_python(script, *overrides, "curation.fraction=0.1", "overwrite=true")
    assert "APC scores (" in replaced and "OPC scores (" in replaced
    assert "top 10% kept" in (results / "q1_table.md").read_text()


TINY_COMPRESSION = [
    "collector.trajectories_per_policy=2",
    "train.k=5",
    "train.inner_steps=2",
    "train.log_interval=3",
    "yardstick.policies=6",
    "yardstick.trajectories_per_policy=1",
    "grid.size=4",
    "grid.size_3d=3",
    "grid.trajectories_per_cell=1",
]


def test_compression_tiny(tmp_path, run_python, refused_python):
    import json
    import time

    import torch

    curation = tiny_curation(run_python, "reacher", tmp_path)
    committed = _committed("compression")
    before = _digests(committed)
    overrides = [
        "envs=[reacher]",
        "seeds=[888,999]",
        "latent_dims_per_env.reacher=[2,3]",  # the 3-dim maps (hopper's ablation) too
        *TINY_COMPRESSION,
        "+train.iterations_per_env.reacher=6",
        f"paths.curation_dir={curation}",
        f"paths.work_dir={tmp_path / 'work'}",
    ]
    stdout = run_python("sota-implementations/compression/compression.py", *overrides)
    assert _digests(committed) == before  # a non-default run never writes over results/
    assert not (tmp_path / "work" / "hydra").exists()  # Hydra makes no folder of its own
    results = tmp_path / "work" / "results"
    for seed in (888, 999):
        for box in ("minmax", "quantile"):
            for suffix in ("", "_d3"):
                figure = results / f"q2_reacher_seed{seed}_{box}{suffix}.png"
                assert figure.stat().st_size > 10_000
    table = (results / "q2_table.md").read_text()
    for combo in ("| APC | action_kl | 888 |", "| OPC | occupancy_kl | 999 |"):
        assert table.count(combo) == 16  # one row per reacher task, box and latent dim
    assert table.count("| reacher | 3 |") == 4 * 8 * 2  # 4 tasks x 8 runs x 2 boxes
    ruler = (results / "q2_yardstick.md").read_text()
    for name in ("untrained autoencoder", "zero mean actions", "dataset mean policy"):
        assert ruler.count(f"| {name} |") == 4  # one per dataset and latent dim
    assert ruler.count("| occupancy KL (OPC) |") == 8
    assert stdout.count("6 iterations x 2 steps") == 16
    late = run_python(
        "sota-implementations/compression/compression.py", *overrides, 'stop_at="2000-01-01 00:00"'
    )
    assert "nothing started: stop_at 2000-01-01 00:00 UTC has passed" in late
    records = results / "records" / "reacher"
    assert_committable(results / "records", "compression")
    run = json.loads((records / "runs" / "OPC_occupancy_kl_d3_seed999.json").read_text())
    assert run["latent_dim"] == 3 and len(run["encoded"][0]) == 3
    assert torch.tensor(run["returns"]["minmax"]["speed"]).shape == (3, 3, 3)
    assert run["made_with"]["commit"]
    logged = tmp_path / "work" / "reacher" / "OPC_occupancy_kl_d2_seed888" / "logs"
    scalars = logged / "OPC_occupancy_kl_d2_seed888" / "scalars"
    assert (scalars / "loss_occupancy_kl.csv").read_text().startswith("3,")
    assert (scalars / "mean_action_error.csv").is_file()
    # a rerun reads the cached results instead of training again
    again = run_python("sota-implementations/compression/compression.py", *overrides)
    assert "iterations x" not in again
    # with a session's end, a run starts only if the longest finished one of its loss and dim
    # fits: the occupancy run of a new seed does not, the action run does
    import shutil

    edited = tmp_path / "edited"
    shutil.copytree(results / "records", edited / "records")
    path = edited / "records" / "reacher" / "runs" / "APC_occupancy_kl_d2_seed888.json"
    run = json.loads(path.read_text())
    run["train_seconds"] = 100_000.0
    as_written(path, run)
    soon = time.strftime("%Y-%m-%d %H:%M", time.gmtime(time.time() + 3600))
    extra = ["seeds=[888,999,777]", "scores=[OPC]", "latent_dims_per_env.reacher=[2]"]
    later = run_python(
        "sota-implementations/compression/compression.py",
        *overrides,
        *extra,
        f"paths.results_dir={edited}",
        f'stop_at="{soon}"',
    )
    assert f"[OPC_occupancy_kl_d2_seed777] not started (stop_at {soon} UTC: " in later
    assert later.count("6 iterations x 2 steps") == 1  # OPC_action_kl_d2_seed777
    # other settings on the same work dir are refused, naming the field
    script = "sota-implementations/compression/compression.py"
    assert "train.bandwidth" in refused_python(script, *overrides, "train.bandwidth=0.3")
    # a worker leaves the runs whose trajectories another process collects to it, and goes on
    busy = tmp_path / "busy"
    store = busy / "reacher" / "trajectories_APC"
    one = ["seeds=[888]", "latent_dims_per_env.reacher=[2]", f"paths.work_dir={busy}"]
    with being_collected(store):
        shared = run_python(script, *overrides, *one)
    for loss in ("action_kl", "occupancy_kl"):
        assert f"[APC_{loss}_d2_seed888] skipped: {str(store)!r} is locked" in shared
    assert shared.count("6 iterations x 2 steps") == 2  # the OPC runs are trained


def test_keep_study_tiny(tmp_path, run_python, refused_python):
    """The keep study trains each variant, writes one record per run and the reference, skips
    the runs with a record, refuses a record of other settings (naming it) and a bad variant,
    and rebuilds its table from the records."""
    import json

    curation = tiny_curation(run_python, "reacher", tmp_path)
    script = "sota-implementations/compression/keep_study.py"
    common = [
        "--env=reacher",
        "--latent-dim=2",
        f"--curation-dir={curation}",
        f"--work-dir={tmp_path / 'work'}",
        "--threads=1",
    ]
    variants = ["--variants", "mixture", "per_policy_1+prio_1_0.5+iters_2", "--projections", "2"]
    variants += ["10"]
    variants += ["--perturbations", "0", "0.5"]
    table = run_python(script, *common, "--iterations=3", *variants)
    records = tmp_path / "work" / "records" / "reacher"
    # the 10 curated policies' own span holds them all: their projection keeps every behavior
    full = json.loads((records / "reference" / "projection_10.json").read_text())["keep"]
    assert all(value == pytest.approx(1.0) for value in full["keep_best"].values()), full
    assert (records / "reference" / "projection_2.json").is_file()
    unperturbed = json.loads((records / "reference" / "perturbation_0.json").read_text())["keep"]
    assert all(value == 1.0 for value in unperturbed["keep_best"].values()), unperturbed
    perturbed = json.loads((records / "reference" / "perturbation_0.5.json").read_text())["keep"]
    assert perturbed["keep_best"] != unperturbed["keep_best"]
    assert sorted(path.name for path in (records / "run").iterdir()) == [
        "mixture_d2_s0.json",
        "per_policy_1+prio_1_0.5+iters_2_d2_s0.json",
    ]
    run = json.loads((records / "run" / "per_policy_1+prio_1_0.5+iters_2_d2_s0.json").read_text())
    assert run["settings"]["priority_alpha"] == 1.0 and run["settings"]["priority_beta"] == 0.5
    assert run["settings"]["iterations"] == 2  # the variant's, not --iterations=3
    assert set(run["keep"]["keep_best"]) == {"speed", "radial", "clockwise", "c-clockwise"}
    assert run["yardstick"]["kl_per_policy"] >= 0
    assert (records / "reference" / "untrained_d2_s0.json").is_file()
    for name in ("untrained_d2_s0", "mixture_d2_s0", "per_policy_1+prio_1_0.5+iters_2_d2_s0"):
        assert f"| {name} |" in table
    assert (records / "keep_study.md").read_text() in table
    before = (records / "run" / "mixture_d2_s0.json").read_text()
    assert "record " not in run_python(script, *common, "--iterations=3", *variants)  # skipped
    assert (records / "run" / "mixture_d2_s0.json").read_text() == before
    refused = refused_python(script, *common, "--iterations=4", "--variants", "mixture")
    assert "mixture_d2_s0.json" in refused and "other settings" in refused
    assert "variant must be" in refused_python(script, *common, "--variants", "mix")


def test_likelihood_study_cache_is_keyed_by_its_settings(tmp_path, run_python, refused_python):
    """Rerun with --iterations 8 or --lr 0.01, the study left its results.json unchanged under
    a header naming the new values: its cache holds its settings, and other ones are refused."""
    import json

    script = "sota-implementations/compression/likelihood_study.py"
    args = [
        "--envs=mountain_car",
        "--variants=fixed_0.1",
        "--num-policies=200",
        "--trajectories=2",
        "--iterations=2",
        "--k=5",
        "--eval-policies=4",
        "--threads=1",
        f"--work-dir={tmp_path / 'work'}",
    ]
    first = run_python(script, *args)
    assert "| mountain_car | fixed_0.1 |" in first
    cache = json.loads((tmp_path / "work" / "mountain_car" / "results.json").read_text())
    assert cache["settings"]["iterations"] == 2 and "fixed_0.1" in cache["results"]
    assert "[mountain_car] fixed_0.1:" not in run_python(script, *args)  # cached
    for changed, field in (("--iterations=3", "iterations"), ("--lr=0.01", "lr")):
        refused = refused_python(script, *args, changed)
        assert "results.json" in refused and field in refused and "other settings" in refused
        assert field in refused_python(script, *args, changed, "--report-only")


def test_pipeline_reaches_the_goal(tmp_path, run_python):
    """Curate, compress, warm start + PGPE on mountain_car: PGPE keeps reaching the goal."""
    import torch

    # the main command at its own scale (the README's quickstart, about a minute): smaller
    # populations reach the goal or not depending on the seed's draws
    overrides = [f"paths.work_dir={tmp_path / 'work'}", f"paths.results_dir={tmp_path / 'results'}"]
    stdout = run_python("sota-implementations/pipeline/pipeline.py", *overrides)
    assert "[1/3 curation] kept 250" in stdout and "[2/3 compression]" in stdout
    assert "[3/3 optimization] 25 generations" in stdout
    assert (tmp_path / "results" / "pipeline_mountain_car_standard.png").stat().st_size > 10_000
    result = torch.load(tmp_path / "work" / "pgpe_standard" / "result.pt", weights_only=True)
    history = result["history"]
    assert len(history) == 25
    # the standard task pays +100 at the goal, minus the action cost: > 80 means every
    # solution of the generation reached it
    assert history[-1]["fitness_mean"] > 80
    assert history[-1]["env_steps"] > result["warm_start_steps"] > 0
    again = run_python("sota-implementations/pipeline/pipeline.py", *overrides)
    assert "[3/3 optimization] 25 generations" in again  # resumed from the saved result


def test_optimization_tiny(tmp_path, run_python, refused_python):
    """Q3 on tiny latent spaces: every method runs once, records its run, lands in the table."""
    import json
    import time
    from pathlib import Path

    import torch

    curation = tiny_curation(run_python, "mountain_car", tmp_path)
    overrides = [
        "env=mountain_car",
        "tasks=[standard]",
        "latent.seeds=[0]",
        "latent.dims_per_env.mountain_car=[1]",
        "latent.trajectories_per_policy=2",
        "latent.train.k=5",
        "latent.train.inner_steps=2",
        "+latent.train.iterations_per_env.mountain_car=3",
        "latent.yardstick.policies=4",
        "latent.yardstick.trajectories_per_policy=1",
        "pgpe.warm_start_codes.base=2",
        "pgpe.warm_start_codes.per_dim=2",
        "pgpe.parameter_seeds=[0]",
        "budget_per_env.mountain_car=1200",
        "evaluation.episodes=2",
        "evaluation.points=2",
        "baselines.seeds=[0,1]",
        "baselines.algorithms=[ddpg]",
        "baselines.init_random_frames_per_env.mountain_car=32",
        "baselines.batch_size=16",
        "baselines.optim_steps_per_batch=2",
        f"paths.curation_dir={curation}",
        f"paths.work_dir={tmp_path / 'work'}",
    ]
    committed_records = _committed("optimization") / "records"
    before = _digests(committed_records)
    # a session's end: past it nothing starts; before it, the resumable runs start and a
    # baseline unit (no finished one yet: 2 h expected) does not
    script = "sota-implementations/optimization/optimization.py"
    late = run_python(script, *overrides, 'stop_at="2000-01-01 00:00"')
    assert "nothing started: stop_at 2000-01-01 00:00 UTC has passed" in late
    # the occupancy latent space is left to the process collecting its trajectories
    store = tmp_path / "work" / "mountain_car" / "trajectories_OPC"
    soon = time.strftime("%Y-%m-%d %H:%M", time.gmtime(time.time() + 3600))
    with being_collected(store):
        early = run_python(script, *overrides, f'stop_at="{soon}"')
    assert f"latent_O_1_0: skipped: {str(store)!r} is locked" in early
    assert early.count(": done (") == 2  # the action latent space, P-PGPE
    assert f"baseline_ddpg_standard: not started (stop_at {soon} UTC" in early
    coverage = tmp_path / "work" / "results" / "q3_mountain_car_coverage.md"
    partial = coverage.read_text()
    assert "(2 of 6;" in partial  # what the table does not hold yet is said
    assert "| ddpg | 0 / 2 |" in partial
    assert "| WS-O-PGPE d1 | 0 / 1 |" in partial and "| A-PGPE d1 | 1 / 1 |" in partial
    stdout = run_python(script, *overrides)
    # a trial never writes results/: its records (and so its tables, which go to the same
    # folder, read below) are elsewhere, and no committed record changed; records that Q3
    # workers add to this checkout meanwhile do not matter
    lines = (early + stdout).splitlines()
    written = [Path(line.removeprefix("record ")) for line in lines if line.startswith("record ")]
    assert written and all(path.is_relative_to(tmp_path) for path in written)
    after = _digests(committed_records)
    assert {path: after.get(path) for path in before} == before
    results = tmp_path / "work" / "results"
    records = results / "records" / "mountain_car"
    names = sorted(str(p.relative_to(records)) for p in records.rglob("*.json"))
    assert names == [
        "baselines/standard_ddpg_s0.json",
        "baselines/standard_ddpg_s1.json",
        "kept/A_d1_s0.json",
        "kept/O_d1_s0.json",
        "latent/A_d1_s0.json",
        "latent/O_d1_s0.json",
        "reference/dataset_best.json",
        "searches/standard_A-PGPE_d1_s0.json",
        "searches/standard_O-PGPE_d1_s0.json",
        "searches/standard_P-PGPE_s0.json",
        "searches/standard_WS-O-PGPE_d1_s0.json",
    ]
    assert_committable(results / "records", "optimization")
    search = json.loads((records / "searches" / "standard_WS-O-PGPE_d1_s0.json").read_text())
    curve = search["curve"]
    assert curve["env_steps"][0] == search["pgpe"]["warm_start_steps"] > 0  # the warm start counts
    assert curve["env_steps"][-1] >= 1200 and search["made_with"]["commit"]
    latent = json.loads((records / "latent" / "O_d1_s0.json").read_text())
    assert {"kl_forward", "kl_reverse", "return_error"} <= set(latent["yardstick"])
    # the line: the best curated policy measured as every curve is, each policy on its own
    from torchrl_opc.curation import CuratedDataset
    from torchrl_opc.envs import make_env
    from torchrl_opc.modules import PolicySpec
    from torchrl_opc.trainers.evaluation import evaluation_returns

    reference = json.loads((records / "reference" / "dataset_best.json").read_text())
    assert reference["evaluation"] == {"episodes": 2, "seed": 0}
    population = CuratedDataset.load(curation / "mountain_car" / "curated_OPC").population(
        PolicySpec.for_env("mountain_car")
    )
    alone = [
        evaluation_returns(make_env("mountain_car", "standard", num_envs=2), population[i], 0)
        for i in range(len(population))
    ]
    means = torch.tensor([r.mean().item() for r in alone])
    assert reference["best"]["standard"] == pytest.approx(means.max().item())
    assert "standard" in reference["best_q1_episode"]
    top = reference["top_policies"]["standard"]  # the best ones, each evaluated alone
    assert len(top["index"]) == min(10, len(means))
    assert top["mean"] == pytest.approx(means[top["index"]].tolist())
    assert top["mean"] == sorted(top["mean"], reverse=True)
    # their reconstructions by each latent space, on the same episodes
    kept = json.loads((records / "kept" / "O_d1_s0.json").read_text())
    standard = kept["tasks"]["standard"]
    assert len(standard["reconstructed"]) == len(top["index"])
    assert kept["evaluation"] == reference["evaluation"]
    assert "| standard | O | 1 | 1 |" in (results / "q3_mountain_car_kept.md").read_text()
    table = (results / "q3_mountain_car.md").read_text()
    assert table.startswith("Made at: mountain_car, budget 1,200 env steps")
    made = table.splitlines()[0]  # every table of the env says what it was made at
    for name in ("kept", "coverage"):
        assert (results / f"q3_mountain_car_{name}.md").read_text().startswith(made + "\n")
    for method, runs in (("WS-O-PGPE d1", 1), ("O-PGPE d1", 1), ("A-PGPE d1", 1), ("ddpg", 2)):
        assert f"| standard | **{method}** | {runs} |" in table
    assert (results / "q3_mountain_car_standard.png").stat().st_size > 10_000
    complete = coverage.read_text()
    assert "(6 of 6;" in complete and "| ddpg | 2 / 2 |" in complete
    assert stdout.count(": done (") == 2  # the occupancy latent space, the ddpg seeds
    again = run_python("sota-implementations/optimization/optimization.py", *overrides)
    assert ": done (" not in again  # every run has its record
    # a latent space's "kept" record is made again from its checkpoint, to the same numbers
    (records / "kept" / "O_d1_s0.json").unlink()
    backfill = run_python(script, *overrides, "part=[kept]")
    assert backfill.count(": done (") == 1  # O only: A's record is there
    again_kept = json.loads((records / "kept" / "O_d1_s0.json").read_text())
    assert again_kept["tasks"] == kept["tasks"]
    # the bold picks among a family's rows with the most runs: a dim of one finished run
    # (here d2, far ahead) is not set above a dim at two
    import shutil

    edited = tmp_path / "edited"
    shutil.copytree(records, edited / "records" / "mountain_car")
    searches = edited / "records" / "mountain_car" / "searches"
    one = json.loads((searches / "standard_O-PGPE_d1_s0.json").read_text())
    as_written(searches / "standard_O-PGPE_d1_s1.json", one)
    one["latent_dim"] = 2
    one["curve"]["return_mean"] = [r + 1000.0 for r in one["curve"]["return_mean"]]
    as_written(searches / "standard_O-PGPE_d2_s0.json", one)
    run_python(script, *overrides, f"paths.results_dir={edited}", "report_only=true")
    rebuilt = (edited / "q3_mountain_car.md").read_text()
    assert "| standard | **O-PGPE d1** | 2 |" in rebuilt
    assert "| standard | O-PGPE d2 | 1 |" in rebuilt
    # a latent space starts only if the longest finished one of its family and dim fits (on
    # a new machine a stopped one resumes nothing), else of its family at another dim
    for family in ("O", "A"):
        path = edited / "records" / "mountain_car" / "latent" / f"{family}_d1_s0.json"
        latent = json.loads(path.read_text())
        latent["train_seconds"] = 100_000.0
        as_written(path, latent)
    later = run_python(
        script,
        *overrides,
        "latent.seeds=[0,1]",
        "latent.dims_per_env.mountain_car=[1,2]",
        f"paths.results_dir={edited}",
        f'stop_at="{soon}"',
    )
    for family in ("O", "A"):
        assert f"latent_{family}_1_1: not started (stop_at {soon} UTC: " in later
        assert f"latent_{family}_2_0: not started (stop_at {soon} UTC: " in later
    assert ": done (" not in later
    # records of another budget are refused by name, not mixed into the table
    other = refused_python(
        script, *overrides, "budget_per_env.mountain_car=999", "report_only=true"
    )
    assert "standard_" in other and "budget" in other
    # a part that is not a list of kinds is refused, not read letter by letter
    assert "part must be a list of" in refused_python(script, *overrides, "part=latent")


def test_q2_high_regions_match_a_flood_fill():
    """Q2's grid table: the cells at half the dataset's best return, their fraction and largest
    face-connected region, against a direct flood fill on random 2-D and 3-D grids."""
    import importlib.util
    import itertools

    import torch

    path = _committed("compression").parent / "utils.py"
    spec = importlib.util.spec_from_file_location("q2_utils", path)
    utils = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(utils)
    generator = torch.Generator().manual_seed(0)
    for shape in ((21, 21), (11, 11, 11)):
        grid = torch.rand(shape, generator=generator) * 100
        high = {cell for cell in itertools.product(*map(range, shape)) if grid[cell] >= 40}
        largest, unseen = 0, set(high)
        while unseen:  # one region per start: every cell reached through face neighbors
            todo, size = [unseen.pop()], 0
            while todo:
                cell, size = todo.pop(), size + 1
                for axis, step in itertools.product(range(len(shape)), (-1, 1)):
                    near = cell[:axis] + (cell[axis] + step,) + cell[axis + 1 :]
                    if near in unseen:
                        unseen.remove(near)
                        todo.append(near)
            largest = max(largest, size)
        fraction, found = utils.high_regions(grid, best=80.0)
        assert found == largest and 1 < largest < len(high)
        assert fraction == pytest.approx(len(high) / grid.numel())
    assert utils.high_regions(grid, best=-5.0)[1] == 0  # no half of a best at or below 0
