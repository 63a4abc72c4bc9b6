"""What verifying a trajectory store costs, against the curation stage that reads it.

The pipeline verifies a store (every committed chunk's SHA-256) before it scores
or trains on it, once per process (``TrajectoryStore.verify(once=True)``). This
times that check on a paper-scale store written by Q1's curation script, against
the OPC scoring of the same store (``occupancy_uniqueness`` at Q1's settings, the
cheapest stage that reads the whole store), in the same run:

    python sota-implementations/curation/curation.py envs=[mountain_car]   # the 1.45 GB store
    python benchmarks/bench_verify.py --env mountain_car

The store's files are read once before the timing, so both measurements start
from the page cache (a cold disk adds the same read to both).
"""

import argparse
import json
import os
import time
from pathlib import Path

import torch

from torchrl_opc.curation import occupancy_uniqueness
from torchrl_opc.data import TrajectoryStore

STRIDE = {"mountain_car": 10, "reacher": 1, "hopper": 2}  # Q1's OPC temporal stride


def main() -> None:
    parser = argparse.ArgumentParser(description="verify() against OPC scoring of one store")
    parser.add_argument("--env", default="mountain_car", choices=sorted(STRIDE))
    parser.add_argument("--store", type=Path, default=None, help="default: Q1's store")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    path = args.store or Path("runs/curation") / args.env / "trajectories"
    store = TrajectoryStore.load(path)
    size = sum(f.stat().st_size for f in (path / "storage").rglob("*.memmap"))
    for file in (path / "storage").rglob("*.memmap"):  # warm the page cache for both
        with open(file, "rb") as handle:
            while handle.read(1 << 24):
                pass
    start = time.perf_counter()
    store.verify()
    verify_s = time.perf_counter() - start
    start = time.perf_counter()
    occupancy_uniqueness(
        store,
        num_components=3,
        covariance_type="full",
        reference=256,
        num_particles=128,
        stride=STRIDE[args.env],
        seed=0,
    )
    score_s = time.perf_counter() - start
    print(
        json.dumps(
            {
                "env": args.env,
                "store_bytes": size,
                "verify_s": round(verify_s, 2),
                "verify_GB_per_s": round(size / verify_s / 1e9, 2),
                "opc_scoring_s": round(score_s, 1),
                "verify_share_of_scoring": round(verify_s / score_s, 4),
                "threads": args.threads,
                "cpu": os.cpu_count(),
            }
        )
    )


if __name__ == "__main__":
    main()
