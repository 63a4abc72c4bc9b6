"""Torch threads of the collectors' step loops on a busy machine: one against two.

Collects ``--num-policies`` random policies (1 trajectory each) in a fresh
process with the loops' torch threads (``torchrl_opc._threads.LOOP_THREADS``)
set to 1 and to 2, alternately, ``--repeats`` times each, while ``--load``
busy processes keep other cores occupied (a shared laptop). Wall times per run.

    python benchmarks/bench_threads.py                        # mountain_car, 5,000 policies
    python benchmarks/bench_threads.py --env hopper --load 0  # an idle machine
"""

import argparse
import multiprocessing as mp
import subprocess
import sys
import time

CODE = """
import sys, tempfile, time, torch
import torchrl_opc._threads
torchrl_opc._threads.LOOP_THREADS = int(sys.argv[3])
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.modules import PolicyPopulation, PolicySpec
env, num = sys.argv[1], int(sys.argv[2])
generator = torch.Generator().manual_seed(0)
pop = PolicyPopulation.uniform(PolicySpec.for_env(env), num, generator=generator)
with tempfile.TemporaryDirectory() as path:
    start = time.perf_counter()
    PolicyPopulationCollector(env, pop, storage_dir=path, progress=False).collect()
    print(f"RESULT {time.perf_counter() - start}")
"""


def spin(stop: float) -> None:
    """Keep one core busy until ``stop`` (time.time())."""
    while time.time() < stop:
        sum(range(10_000))


def collect_seconds(env: str, num_policies: int, threads: int) -> float:
    """Wall time of one collection in a fresh process."""
    out = subprocess.run(
        [sys.executable, "-c", CODE, env, str(num_policies), str(threads)],
        capture_output=True,
        text=True,
        check=True,
    )
    return float(next(ln for ln in out.stdout.splitlines() if ln.startswith("RESULT")).split()[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="mountain_car")
    parser.add_argument("--num-policies", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--load", type=int, default=1, help="busy processes beside the run")
    args = parser.parse_args()
    spinners = [
        mp.Process(target=spin, args=(time.time() + 3600,), daemon=True) for _ in range(args.load)
    ]
    for proc in spinners:
        proc.start()
    try:
        times = {1: [], 2: []}
        for _ in range(args.repeats):
            for threads in (1, 2):
                times[threads].append(collect_seconds(args.env, args.num_policies, threads))
                print(threads, f"{times[threads][-1]:.1f} s")
    finally:
        for proc in spinners:
            proc.terminate()
    print(f"\n{args.env}, {args.num_policies:,} policies, {args.load} busy process(es) beside it")
    print("| loop torch threads | wall time per run |")
    print("|---|---|")
    for threads, runs in times.items():
        print(f"| {threads} | {' / '.join(f'{t:.1f} s' for t in runs)} |")


if __name__ == "__main__":
    main()
