"""Collection speed on one's own envs: HalfCheetah-v5 (native) and Pendulum-v1 (fallback).

Measured in the same run on the same machine, valid env-steps per second:

* ``collector``: :class:`PolicyPopulationCollector` rolling ``--num-policies``
  random policies (one trajectory each) on ``make_env(env_id)``: for
  HalfCheetah the :class:`GymnasiumMujocoEnv` (batched physics, Gymnasium's
  own step per slot), for Pendulum the :class:`SerialFallbackEnv` (TorchRL's
  ``GymEnv`` per slot);
* ``plain``: one Gymnasium env and one ``nn.Module`` policy
  (:class:`PolicyMLP`), policy after policy;
* ``ceiling`` (HalfCheetah): open-loop ``mujoco.batch`` stepping of the same
  model, as many simulations, no policy and no Gymnasium code, env-steps
  (``frame_skip`` physics steps) per second.

    python benchmarks/bench_gymnasium_envs.py      # about a minute
"""

import argparse
import os
import time

import gymnasium as gym
import mujoco
import mujoco.batch
import numpy as np
import torch
from bench_collection import collector_steps_per_s  # the same measurement as the paper's envs

from torchrl_opc.modules import PolicyPopulation, PolicySpec


def plain_steps_per_s(env_id: str, num_policies: int, action_scale: float) -> float:
    """Env-steps per second of one Gymnasium env and one ``nn.Module`` policy."""
    spec = PolicySpec.for_env(env_id)
    population = PolicyPopulation.uniform(
        spec, num_policies, generator=torch.Generator().manual_seed(0)
    )
    env = gym.make(env_id)
    steps, start = 0, time.perf_counter()
    for i in range(num_policies):
        policy = population.to_module(i)
        obs, _ = env.reset(seed=i)
        done = False
        while not done:
            with torch.no_grad():
                mean, _ = policy(torch.as_tensor(obs, dtype=torch.float32))
            obs, _, terminated, truncated, _ = env.step(mean.numpy() * action_scale)
            done = terminated or truncated
            steps += 1
    return steps / (time.perf_counter() - start)


def ceiling_steps_per_s(env_id: str, num_sims: int, steps: int, num_threads: int) -> float:
    """Env-steps per second of open-loop ``mujoco.batch`` stepping on the env's model."""
    env = gym.make(env_id).unwrapped
    sims = mujoco.batch.Batch(env.model, num_sims, nthread=num_threads)
    sims.reset()
    ctrl = sims.bind("ctrl")
    controls = np.random.default_rng(0).uniform(-1, 1, (steps, *ctrl.shape))
    start = time.perf_counter()
    for t in range(steps):
        ctrl[:] = controls[t]
        sims.step(nstep=env.frame_skip)
    return num_sims * steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cheetah-policies", type=int, default=64)
    parser.add_argument("--pendulum-policies", type=int, default=64)
    parser.add_argument("--plain-policies", type=int, default=4)
    args = parser.parse_args()
    threads = len(os.sched_getaffinity(0))
    rows = []
    collector = collector_steps_per_s("HalfCheetah-v5", args.cheetah_policies, seed=0)
    plain = plain_steps_per_s("HalfCheetah-v5", args.plain_policies, 1.0)
    ceiling = ceiling_steps_per_s("HalfCheetah-v5", args.cheetah_policies, 1000, threads)
    rows.append(("HalfCheetah-v5 (native)", collector, plain, ceiling))
    collector = collector_steps_per_s("Pendulum-v1", args.pendulum_policies, seed=0)
    plain = plain_steps_per_s("Pendulum-v1", 4 * args.plain_policies, 2.0)
    rows.append(("Pendulum-v1 (fallback)", collector, plain, None))
    print(f"{threads} CPUs")
    print("| env | collector steps/s | plain steps/s | x plain | ceiling steps/s | x ceiling |")
    print("|---|---|---|---|---|---|")
    for name, collector, plain, ceiling in rows:
        tail = "- | -" if ceiling is None else f"{ceiling:,.0f} | **{collector / ceiling:.2f}**"
        print(
            f"| {name} | {collector:,.0f} | {plain:,.0f} | **{collector / plain:.1f}** | {tail} |"
        )


if __name__ == "__main__":
    main()
