"""Collection speed: the population collector against the plain way and the MuJoCo ceiling.

For each env, measured in the same run on the same machine:

* ``collector``: :class:`PolicyPopulationCollector` rolling ``--num-policies``
  random policies (1 trajectory each, one row per population seed in
  ``--seeds``), valid env-steps per second;
* ``plain``: what a user would write: one gymnasium env and one ``nn.Module``
  policy, policy after policy, episode after episode;
* ``ceiling`` (MuJoCo envs): open-loop ``mujoco.rollout`` with 2 threads on the
  same model, no policy, env-steps (``frame_skip`` physics steps) per second.

``--full`` also collects 50,000 policies x 1 trajectory per env in a fresh
process and reports its wall time, peak memory (max RSS) and the store's size
on disk per valid step against the raw bytes of one step's entries.

    python benchmarks/bench_collection.py            # ratios, ~2 minutes
    python benchmarks/bench_collection.py --full     # plus the 50k collections
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch

from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.modules import PolicyPopulation, PolicySpec

GYM_IDS = {
    "mountain_car": "MountainCarContinuous-v0",
    "reacher": "Reacher-v5",
    "hopper": "Hopper-v5",
}
REACHER_OBS = [0, 1, 2, 3, 6, 7]  # gymnasium's Reacher-v5 observation without the target


def random_population(env_name: str, num_policies: int, seed: int = 0) -> PolicyPopulation:
    """The paper's random policies (App. E), seeded."""
    spec = PolicySpec.for_env(env_name)
    return PolicyPopulation.uniform(
        spec, num_policies, generator=torch.Generator().manual_seed(seed)
    )


def collector_steps_per_s(env_name: str, num_policies: int, seed: int) -> float:
    """Valid env-steps per second of the population collector."""
    population = random_population(env_name, num_policies, seed)
    with tempfile.TemporaryDirectory() as path:
        start = time.perf_counter()
        store = PolicyPopulationCollector(
            env_name, population, storage_dir=path, progress=False
        ).collect()
        seconds = time.perf_counter() - start
    return store.num_steps / seconds


def plain_steps_per_s(env_name: str, num_policies: int, budget_s: float = 20.0) -> float:
    """One gymnasium env, one nn.Module policy at a time: the plain way."""
    population = random_population(env_name, num_policies)
    env = gym.make(GYM_IDS[env_name])
    steps, start = 0, time.perf_counter()
    for i in range(num_policies):
        policy = population.to_module(i)
        obs, _ = env.reset(seed=i)
        done = False
        while not done:
            if env_name == "reacher":
                obs = obs[REACHER_OBS]
            with torch.no_grad():
                action = policy(torch.as_tensor(obs, dtype=torch.float32))[0].numpy()
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            steps += 1
        if time.perf_counter() - start > budget_s:
            break
    return steps / (time.perf_counter() - start)


def ceiling_steps_per_s(env_name: str, num_slots: int = 8192, env_steps: int = 50) -> float:
    """Open-loop mujoco.rollout, 2 threads, same model: physics only."""
    import mujoco
    from mujoco import rollout

    env = gym.make(GYM_IDS[env_name]).unwrapped
    model, frame_skip = env.model, env.frame_skip
    data = [mujoco.MjData(model) for _ in range(2)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data[0], state, spec)
    initial = np.tile(state, (num_slots, 1))
    control = np.random.default_rng(0).uniform(-1, 1, (num_slots, env_steps * frame_skip, model.nu))
    with rollout.Rollout(nthread=2) as runner:
        runner.rollout(model, data, initial, control[:, :frame_skip])  # warm-up
        start = time.perf_counter()
        runner.rollout(model, data, initial, control)
        seconds = time.perf_counter() - start
    return num_slots * env_steps / seconds


def full_collection(env_name: str, num_policies: int) -> dict:
    """Collect ``num_policies`` x 1 trajectory in a fresh process: wall time and max RSS."""
    code = (
        "import sys, time, resource, tempfile, torch\n"
        "sys.path.insert(0, 'benchmarks')\n"
        "from bench_collection import random_population\n"
        "from torchrl_opc.collectors import PolicyPopulationCollector\n"
        f"pop = random_population({env_name!r}, {num_policies})\n"
        "with tempfile.TemporaryDirectory() as path:\n"
        "    t = time.perf_counter()\n"
        f"    store = PolicyPopulationCollector({env_name!r}, pop, storage_dir=path,\n"
        "                                      progress=False).collect()\n"
        "    s = time.perf_counter() - t\n"
        "    from pathlib import Path\n"
        "    disk = sum(f.stat().st_size for f in Path(path).rglob('*') if f.is_file())\n"
        "    raw = sum(v[0].numel() * v.element_size() for v in store.steps().values(True, True))\n"
        "    steps = store.num_steps\n"
        "rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20\n"
        "print(f'RESULT {s} {steps} {rss} {disk} {raw}')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("RESULT"))
    seconds, steps, rss, disk, raw = map(float, line.split()[1:])
    return {
        "seconds": seconds,
        "env_steps": int(steps),
        "peak_rss_gib": rss,
        "disk_bytes_per_step": disk / steps,
        "x_raw": disk / (steps * raw),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(GYM_IDS))
    parser.add_argument("--num-policies", type=int, default=4096)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1], help="population seeds")
    parser.add_argument("--full", action="store_true", help="also time 50,000 policies per env")
    args = parser.parse_args()
    torch.set_num_threads(2)
    results = {}
    for env_name in args.envs:
        plain = plain_steps_per_s(env_name, 200)
        ceiling = ceiling_steps_per_s(env_name) if env_name != "mountain_car" else None
        for seed in args.seeds:
            row = {"collector": collector_steps_per_s(env_name, args.num_policies, seed)}
            row["plain"] = plain
            row["x_plain"] = row["collector"] / plain
            if ceiling is not None:
                row["ceiling"] = ceiling
                row["x_ceiling"] = row["collector"] / ceiling
            results[env_name, seed] = row
            print(env_name, seed, json.dumps(row))
        if args.full:
            results[env_name, args.seeds[0]]["full_50k"] = full_collection(env_name, 50_000)
    print(
        "\n| env | population seed | collector steps/s | plain steps/s | x plain | "
        "ceiling steps/s | x ceiling |"
    )
    print("|---|---|---|---|---|---|---|")
    for (env_name, seed), row in results.items():
        ceiling = f"{row['ceiling']:,.0f} | {row['x_ceiling']:.2f}" if "ceiling" in row else "- | -"
        print(
            f"| {env_name} | {seed} | {row['collector']:,.0f} | {row['plain']:,.0f} | "
            f"{row['x_plain']:.1f} | {ceiling} |"
        )
    if args.full:
        print(
            "\n| env | 50k x 1 trajectory: wall time | env-steps | peak RSS | "
            "store bytes / valid step | x raw |"
        )
        print("|---|---|---|---|---|---|")
        for (env_name, _), row in results.items():
            if "full_50k" in row:
                full = row["full_50k"]
                print(
                    f"| {env_name} | {full['seconds']:.0f} s | {full['env_steps']:,} | "
                    f"{full['peak_rss_gib']:.1f} GiB | {full['disk_bytes_per_step']:.1f} | "
                    f"{full['x_raw']:.3f} |"
                )


if __name__ == "__main__":
    main()
