"""What verifying a trajectory store costs, against the curation stage that reads it.

The pipeline verifies a store (every committed chunk's SHA-256) before it scores
or trains on it, once per process (``TrajectoryStore.verify(once=True)``). This
times that check on a paper-scale store written by Q1's curation script, against
the OPC scoring of the same store (``occupancy_uniqueness`` at Q1's settings, the
cheapest stage that reads the whole store), in the same run:

    python sota-implementations/curation/curation.py envs=[mountain_car]   # the 1.45 GB store
    python benchmarks/bench_verify.py --env mountain_car

The store is verified once before the timing, which reads it into the page
cache, so both measurements start from there (a cold disk adds the same read to
both). The OPC settings are read from Q1's ``config.yaml``.
"""

import argparse
import json
import os
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from torchrl_opc.curation import occupancy_uniqueness
from torchrl_opc.data import TrajectoryStore
from torchrl_opc.envs import ENV_NAMES

Q1_CONFIG = Path(__file__).resolve().parents[1] / "sota-implementations/curation/config.yaml"


def main() -> None:
    parser = argparse.ArgumentParser(description="verify() against OPC scoring of one store")
    parser.add_argument("--env", default="mountain_car", choices=sorted(ENV_NAMES))
    parser.add_argument("--store", type=Path, default=None, help="default: Q1's store")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    path = args.store or Path("runs/curation") / args.env / "trajectories"
    store = TrajectoryStore.load(path)
    size = sum(f.stat().st_size for f in (path / "storage").rglob("*.memmap"))
    store.verify()  # reads the store into the page cache, for both timings
    start = time.perf_counter()
    store.verify()
    verify_s = time.perf_counter() - start
    start = time.perf_counter()
    q1 = OmegaConf.load(Q1_CONFIG)
    opc = q1.opc
    occupancy_uniqueness(
        store,
        num_components=opc.num_components,
        covariance_type=opc.covariance_type,
        backend=opc.backend,
        reference=opc.reference,
        num_particles=opc.num_particles,
        stride=opc.stride_per_env.get(args.env, 1),
        seed=q1.seed,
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
