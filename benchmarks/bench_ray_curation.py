"""Curation through the Ray backend against the local one: wall time and peak memory.

Collects ``--num-policies`` random reacher policies (1 trajectory each) and
scores them with the OPC uniqueness (GMMs fitted per store chunk), once with
``backend="local"`` / ``executor="local"`` and once through a local Ray of
``--ray-cpus`` CPUs (chunk tasks of one CPU each), each in a fresh process,
and checks that both give the same store and the same scores. Peak memory is
the driver's max RSS plus, for Ray, the peak of its workers' summed RSS
sampled every 0.2 s.

    python benchmarks/bench_ray_curation.py                       # 200,000 policies
    python benchmarks/bench_ray_curation.py --num-policies 20000  # a quick look
"""

import argparse
import json
import subprocess
import sys
import tempfile

CODE = """
import json, resource, sys, threading, time
from pathlib import Path
import torch
sys.path.insert(0, "benchmarks")
from bench_collection import random_population
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import occupancy_uniqueness

backend, num, cpus, path = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
options = None
peak_workers = [0]
if backend == "ray":
    import ray
    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    options = {"remote_config": {"num_cpus": 1}}

    def watch():
        while True:
            total = 0
            for proc in Path("/proc").iterdir():
                try:
                    if b"ray::" in (proc / "cmdline").read_bytes():
                        rss = (proc / "statm").read_text().split()[1]
                        total += int(rss) * 4096
                except (OSError, ValueError, IndexError):
                    continue
            peak_workers[0] = max(peak_workers[0], total)
            time.sleep(0.2)

    threading.Thread(target=watch, daemon=True).start()
pop = random_population("reacher", num)
start = time.perf_counter()
store = PolicyPopulationCollector(
    "reacher", pop, storage_dir=path, progress=False, backend=backend, backend_options=options
).collect()
collect_s = time.perf_counter() - start
start = time.perf_counter()
scores = occupancy_uniqueness(store, seed=0, executor=backend, executor_options=options)["score"]
score_s = time.perf_counter() - start
torch.save(scores, Path(path) / "scores.pt")
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print("RESULT " + json.dumps({
    "collect_s": collect_s, "score_s": score_s, "driver_peak_gib": rss / 2**30,
    "workers_peak_gib": peak_workers[0] / 2**30, "steps": store.num_steps,
}))
"""


def run(backend: str, num_policies: int, cpus: int, path: str) -> dict:
    """One curation in a fresh process; its timings and memory."""
    out = subprocess.run(
        [sys.executable, "-c", CODE, backend, str(num_policies), str(cpus), path],
        capture_output=True,
        text=True,
        check=True,
    )
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-policies", type=int, default=200_000)
    parser.add_argument("--ray-cpus", type=int, default=2)
    args = parser.parse_args()
    import torch

    from torchrl_opc._io import safe_torch_load
    from torchrl_opc.data import TrajectoryStore

    results = {}
    with tempfile.TemporaryDirectory() as root:
        for backend in ("local", "ray"):
            results[backend] = run(backend, args.num_policies, args.ray_cpus, f"{root}/{backend}")
            print(backend, json.dumps(results[backend]))
        local, ray = (TrajectoryStore.load(f"{root}/{b}") for b in ("local", "ray"))
        same_store = bool((local.steps() == ray.steps()).all())
        same_scores = torch.equal(
            *(safe_torch_load(f"{root}/{b}/scores.pt", "scores") for b in ("local", "ray"))
        )
    print(
        f"\n{args.num_policies:,} reacher policies; same store: {same_store}, same scores: "
        f"{same_scores}"
    )
    print("| backend | collect | score | driver peak RSS | Ray workers' peak RSS |")
    print("|---|---|---|---|---|")
    for backend, row in results.items():
        print(
            f"| {backend} | {row['collect_s']:.0f} s | {row['score_s']:.0f} s | "
            f"{row['driver_peak_gib']:.2f} GiB | {row['workers_peak_gib']:.2f} GiB |"
        )


if __name__ == "__main__":
    main()
