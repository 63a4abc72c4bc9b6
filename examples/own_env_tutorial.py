"""
OPC on your own environment: HalfCheetah-v5 with tasks of your own, all three stages.
=====================================================================================

Occupancy-based Policy Compression needs no reward until the very end: random
policies are rolled out reward-free, the ones that visit unusual states are kept,
their parameters are compressed into a small latent space with the occupancy
loss, and only then is a task given, to a search in that latent space. This
script does it on Gymnasium's HalfCheetah-v5 (batched natively by
``torchrl_opc.envs.make_env``; any registered Gymnasium MuJoCo id works the
same way, see ``docs/ENV_CONTRACT.md``) with three tasks defined here:

* ``forward`` and ``backward``: run in +x or in -x (the env's ``x_velocity``,
  which it stores every step once a task declares it);
* ``upright``: keep the torso level (cosine of its pitch, from the observation
  alone); a flipped cheetah earns -1 a step.

Then, through the public APIs:

1. curation: ``--num-policies`` random policies, one reward-free episode each
   (``PolicyPopulationCollector`` into a ``TrajectoryStore``), scored by OPC
   (``occupancy_uniqueness``, eq. 5) and by APC (``action_novelty``, eq. 2), the
   top ``--fraction`` kept (``select_top``, ``CuratedDataset``); the returns of
   every task are recomputed from the stored trajectories
   (``store.episode_returns(task)``), with no second rollout;
2. compression: ``--trajectories-per-policy`` episodes of each curated policy
   (``policy_dataset``), a ``PolicyAutoencoder`` trained with ``OccupancyKLLoss``
   by ``CompressionTrainer`` (Alg. 1) and judged by the rollout yardstick
   (``CompressionYardstick``: originals and reconstructions from the same
   initial states, their occupancy KL and per-task return errors);
3. latent search on ``--task``: the latent warm start (``latent_warm_start``),
   then PGPE (``PGPETrainer``) over the codes of the frozen decoder
   (``LatentDecoderActor``).

Figures (``--out-dir``): ``curation_returns.png`` (per task: the returns of the
population, of the OPC-curated and of the APC-curated policies),
``compression.png`` (the training loss and the yardstick's KL per iteration),
``latent_search.png`` (PGPE's best and mean return per generation). A table of
the results is printed at the end. Every draw is seeded (``--seed``); the
trajectory stores live in a temporary directory that is removed at the end.

    python examples/own_env_tutorial.py --out-dir runs/own_env_tutorial   # a few minutes
    python examples/own_env_tutorial.py --out-dir /tmp/t --tiny           # seconds

``--episode-steps N`` (``--tiny``: 50) registers your own variant of the body, a
Gymnasium id of HalfCheetah with ``N``-step episodes, as you would register a
robot of your own (an ``xml_file`` in ``kwargs``); the default uses
HalfCheetah-v5 itself (1,000 steps).

What the default run prints (seeds 0, 1, 2 measured on a 2-core AMD EPYC, 4.5-8
min each with other jobs running, most of it compression and curation): the
OPC-curated policies are the unusual ones, mostly flipped over (mean
``upright`` return -243 / -95 / -148 against 410 / 388 / 401 for the whole
population); in 60 iterations the compression lowers the reconstructions'
``forward`` return error in two seeds of three (122 -> 128, 362 -> 140,
202 -> 129) while their rollout KL does not move (25.3 -> 22.1, 19.0 -> 21.1,
20.9 -> 21.6): 60 mini-batches over 60 curated policies is far from the
paper's scale; and PGPE's 15
generations of 8 climb from the warm start's 10 / 3 / 18 to 12 / 81 / 49,
far below the best curated policy (481 / 410 / 372). The tutorial shows the
stages on your own env, not a solved task: more policies, iterations and
generations are the knobs (each is an argument). At ``--tiny`` scale the
numbers mean nothing: it checks that every stage runs.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import gymnasium
import matplotlib
import mujoco
import torch
from tensordict import TensorDictBase

from torchrl_opc._loggers import quiet_torchrl_info
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import (
    CuratedDataset,
    action_novelty,
    occupancy_uniqueness,
    sample_states,
    select_top,
)
from torchrl_opc.data import policy_dataset
from torchrl_opc.envs import ENV_CLASSES, make_env, register_task
from torchrl_opc.evaluation import CompressionYardstick
from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicyPopulation, PolicySpec
from torchrl_opc.objectives import OccupancyKLLoss
from torchrl_opc.optim import PGPE
from torchrl_opc.trainers import (
    CompressionTrainer,
    PGPETrainer,
    evaluate_latents,
    latent_warm_start,
)

matplotlib.use("Agg")  # files only, no window
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the backend)

TASKS = ("forward", "backward", "upright")


# ---------------------------------------------------------------- your tasks


def forward(td: TensorDictBase) -> torch.Tensor:
    """Run in +x: the torso's x-velocity after the step."""
    return td["next", "x_velocity"].clone()


def backward(td: TensorDictBase) -> torch.Tensor:
    """Run in -x."""
    return -td["next", "x_velocity"]


def upright(td: TensorDictBase) -> torch.Tensor:
    """Keep the torso level: cosine of its pitch (observation entry 1), -1 when flipped."""
    return torch.cos(td["next", "observation"][..., 1:2])


def own_env(episode_steps: int | None) -> str:
    """The env id: HalfCheetah-v5 itself, or your own registered variant of it."""
    if episode_steps is None:
        return "HalfCheetah-v5"
    env_id = f"TutorialHalfCheetah{episode_steps}-v5"
    gymnasium.register(
        env_id,
        entry_point="gymnasium.envs.mujoco.half_cheetah_v5:HalfCheetahEnv",
        max_episode_steps=episode_steps,  # kwargs={"xml_file": ...} for a body of your own
    )
    return env_id


_REPORTED: set[str] = set()


def report_mujoco_warning(message: str) -> None:
    """Print each MuJoCo warning once (HalfCheetah's XML has a deprecated attribute).

    MuJoCo's own handler prints it at every model load and appends it to
    ``./MUJOCO_LOG.TXT``.
    """
    if message not in _REPORTED:
        _REPORTED.add(message)
        print(f"MuJoCo warning: {message}", file=sys.stderr)


# ---------------------------------------------------------------- the figures


def plot_curation(path: Path, returns: dict, kept: dict[str, torch.Tensor]) -> None:
    fig, axes = plt.subplots(1, len(returns), figsize=(4 * len(returns), 3.2))
    for ax, (task, values) in zip(axes, returns.items(), strict=True):
        bins = torch.linspace(values.min().item(), values.max().item() + 1e-6, 25).numpy()
        ax.hist(values.numpy(), bins=bins, density=True, alpha=0.4, label="population")
        for name, ids in kept.items():
            ax.hist(values[ids].numpy(), bins=bins, density=True, histtype="step", lw=2, label=name)
        ax.set_xlabel(f"return on {task!r}")
        ax.set_ylabel("density")
    axes[0].legend()
    fig.suptitle("curation: returns of the random and of the curated policies")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_compression(path: Path, loss: torch.Tensor, yardstick: list[tuple[int, float]]) -> None:
    fig, (ax_loss, ax_kl) = plt.subplots(1, 2, figsize=(9, 3.2))
    ax_loss.plot(range(1, len(loss) + 1), loss.numpy())
    ax_loss.set_xlabel("iteration (mini-batch)")
    ax_loss.set_ylabel("occupancy KL loss")
    iterations, kls = zip(*yardstick, strict=True)
    ax_kl.plot(iterations, kls, marker="o")
    ax_kl.set_xlabel("iteration (mini-batch)")
    ax_kl.set_ylabel("rollout KL(originals || reconstructions)")
    fig.suptitle("compression: the loss, and the rollout yardstick that judges it")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_search(path: Path, task: str, history: list[dict], references: dict[str, float]) -> None:
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    generations = range(1, len(history) + 1)
    ax.plot(generations, [h["best"] for h in history], marker="o", label="best of generation")
    ax.plot(generations, [h["mean"] for h in history], label="mean of generation")
    for (name, value), style in zip(references.items(), ("--", ":", "-."), strict=True):
        ax.axhline(value, ls=style, color="gray", label=name)
    ax.set_xlabel("PGPE generation")
    ax.set_ylabel(f"episode return on {task!r}")
    ax.legend(fontsize=7)
    fig.suptitle("latent search: PGPE over the decoder's codes")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------- the three stages


def main() -> None:
    parser = argparse.ArgumentParser(
        description="OPC on your own environment: HalfCheetah-v5, tasks of your own, all stages."
    )
    parser.add_argument("--out-dir", type=Path, required=True, help="where the figures go")
    parser.add_argument("--tiny", action="store_true", help="a smoke run of a few seconds")
    parser.add_argument("--episode-steps", type=int, default=None, help="own variant's horizon")
    parser.add_argument("--num-policies", type=int, default=600)
    parser.add_argument("--fraction", type=float, default=0.1, help="kept by curation")
    parser.add_argument("--trajectories-per-policy", type=int, default=3)
    parser.add_argument("--latent-dim", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=60, help="compression mini-batches")
    parser.add_argument("--inner-steps", type=int, default=5)  # I of Alg. 1
    parser.add_argument("--particle-stride", type=int, default=10)
    parser.add_argument("--yardstick-policies", type=int, default=20)
    parser.add_argument("--yardstick-interval", type=int, default=20)
    parser.add_argument("--task", default="forward", choices=TASKS, help="of the latent search")
    parser.add_argument("--warm-start-codes", type=int, default=24)
    parser.add_argument("--generations", type=int, default=15)
    parser.add_argument("--popsize", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.tiny:  # everything small: what the test suite runs
        args.episode_steps = args.episode_steps or 50
        args.num_policies, args.fraction, args.trajectories_per_policy = 40, 0.25, 2
        args.iterations, args.inner_steps, args.particle_stride = 6, 2, 2
        args.yardstick_policies, args.yardstick_interval = 5, 3
        args.warm_start_codes, args.generations, args.popsize = 6, 3, 4
    torch.manual_seed(args.seed)
    mujoco.set_mju_user_warning(report_mujoco_warning)  # not into ./MUJOCO_LOG.TXT
    args.out_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    # 0. your env and your tasks: each task is a function of one stored transition
    env_name = own_env(args.episode_steps)
    register_task(env_name, "forward", forward, keys=["x_velocity"])
    register_task(env_name, "backward", backward, keys=["x_velocity"])
    register_task(env_name, "upright", upright)  # reads the observation only
    max_steps = ENV_CLASSES[env_name].MAX_STEPS
    spec = PolicySpec.for_env(env_name)  # observation bounds from a seeded pilot rollout
    print(
        f"{env_name}: {spec.obs_dim}-dim observations, {spec.action_dim}-dim actions, "
        f"{max_steps}-step episodes, policies of {spec.num_params} parameters"
    )

    with tempfile.TemporaryDirectory(prefix="opc_own_env_") as tmp:
        # 1. curation: random policies, one reward-free episode each, scored, top fraction kept
        start = time.perf_counter()
        population = PolicyPopulation.uniform(
            spec, args.num_policies, generator=torch.Generator().manual_seed(args.seed)
        )
        store = PolicyPopulationCollector(
            env_name,
            population,
            storage_dir=Path(tmp, "population"),
            seed=args.seed,
            progress=False,
        ).collect()  # task=None: no reward is stored, every task is scored afterwards
        trajectories = store.trajectories(["observation"])  # [M, 1, T], padded
        opc = occupancy_uniqueness(trajectories, stride=5, seed=args.seed)["score"]
        apc = action_novelty(population, sample_states(trajectories, 100, seed=args.seed))
        curated = {
            name: CuratedDataset.from_scores(population, s, select_top(s, args.fraction), name)
            for name, s in (("OPC", opc), ("APC", apc))
        }
        returns = {task: store.episode_returns(task).mean(1) for task in TASKS}  # [M] each
        timings["curation"] = time.perf_counter() - start
        plot_curation(
            args.out_dir / "curation_returns.png",
            returns,
            {f"{n}-curated": d.policy_ids for n, d in curated.items()},
        )
        dataset = curated["OPC"]

        # 2. compression: trajectories of the curated policies, an autoencoder, the OPC loss
        start = time.perf_counter()
        store = PolicyPopulationCollector(
            env_name,
            dataset.population(spec),
            trajectories_per_policy=args.trajectories_per_policy,
            storage_dir=Path(tmp, "curated"),
            seed=args.seed,
            progress=False,
        ).collect()
        data = policy_dataset(dataset.params, store).to_tensordict()  # into RAM
    # (the temporary stores are gone from here on)

    autoencoder = PolicyAutoencoder.from_dataset(dataset.params, latent_dim=args.latent_dim)
    yardstick = CompressionYardstick.on_subset(
        env_name,
        dataset.params,
        args.yardstick_policies,
        subset_seed=args.seed,
        trajectories_per_policy=2,
        seed=args.seed,
    )
    untrained = yardstick(autoencoder)
    trainer = CompressionTrainer(
        OccupancyKLLoss(autoencoder, spec, k=30, particle_stride=args.particle_stride),
        data,
        lr=3e-3,
        batch_size=min(5, len(data)),
        inner_steps=args.inner_steps,
        iterations=args.iterations,
        yardstick=yardstick,
        yardstick_interval=args.yardstick_interval,
        seed=args.seed,
        progress=False,
    )
    history = trainer.train()
    trained = trainer.yardstick_history[-1]
    timings["compression"] = time.perf_counter() - start
    plot_compression(
        args.out_dir / "compression.png",
        history["loss_occupancy_kl"],
        [(0, untrained["kl_forward"].item())]
        + [(h["iteration"], h["yardstick/kl_forward"]) for h in trainer.yardstick_history],
    )

    # 3. latent search: warm start among random codes, then PGPE, on one of your tasks
    start = time.perf_counter()
    with torch.no_grad():
        codes = autoencoder.encode(dataset.params)  # the box the search draws in
    actor = LatentDecoderActor(autoencoder, spec)
    best_code, _, warm_returns, _ = latent_warm_start(
        actor,
        make_env(env_name, args.task, num_envs=args.warm_start_codes, seed=args.seed),
        codes,
        max_steps,
        generator=torch.Generator().manual_seed(args.seed),
    )
    pgpe = PGPE(
        args.latent_dim,
        args.popsize,
        center_init=best_code,
        stdev_init=0.1,
        center_lr=0.05,
        stdev_lr=0.05,
        seed=args.seed,
    )
    search = PGPETrainer(
        pgpe,
        actor,
        make_env(env_name, args.task, num_envs=args.popsize, seed=args.seed),
        generations=args.generations,
        max_steps=max_steps,
        seed=args.seed,
        progress_bar=False,
    )
    generations: list[dict] = []

    def record(batch: TensorDictBase) -> None:
        fitness = search.loss_module.fitness(batch)[0]  # the generation's returns
        generations.append({"best": fitness.max().item(), "mean": fitness.mean().item()})

    search.register_op("post_steps_log", record)
    search.train()
    final_returns, _ = evaluate_latents(  # the final center, 4 fresh episodes
        actor,
        make_env(env_name, args.task, num_envs=4, seed=args.seed + 1),
        pgpe.center.detach().expand(4, -1),
        max_steps,
    )
    timings["latent search"] = time.perf_counter() - start
    best_random = returns[args.task].max().item()
    best_curated = returns[args.task][dataset.policy_ids].max().item()
    plot_search(
        args.out_dir / "latent_search.png",
        args.task,
        generations,
        {
            f"best of {args.num_policies} random policies": best_random,
            f"best of {len(dataset.params)} OPC-curated": best_curated,
            "best warm-start code": warm_returns.max().item(),
        },
    )

    # the results, as a short table
    rows = [
        ("curation", "policies kept (OPC, APC)", f"{len(dataset.params)} of {args.num_policies}")
    ]
    for task in TASKS:
        means = [returns[task].mean()] + [
            returns[task][d.policy_ids].mean() for d in curated.values()
        ]
        rows.append(
            (
                "curation",
                f"mean {task} return: all / OPC / APC",
                " / ".join(f"{m.item():.1f}" for m in means),
            )
        )
    rows += [
        (
            "compression",
            "rollout KL fwd: untrained -> trained",
            f"{untrained['kl_forward'].item():.2f} -> {trained['yardstick/kl_forward']:.2f}",
        ),
        (
            "compression",
            f"return error on {args.task!r}: untrained -> trained",
            f"{untrained['return_error', args.task].item():.1f} -> "
            f"{trained[f'yardstick/return_error/{args.task}']:.1f}",
        ),
        (
            "latent search",
            f"best {args.task!r} return: random pop. / curated",
            f"{best_random:.1f} / {best_curated:.1f}",
        ),
        (
            "latent search",
            "warm start best -> PGPE best generation",
            f"{warm_returns.max().item():.1f} -> {max(g['best'] for g in generations):.1f}",
        ),
        ("latent search", "final center, mean of 4 episodes", f"{final_returns.mean().item():.1f}"),
    ]
    rows += [("time", f"{stage} (s)", f"{seconds:.1f}") for stage, seconds in timings.items()]
    width = max(len(r[1]) for r in rows)
    print(f"\n{'stage':<14} {'what':<{width}}  value")
    for stage, what, value in rows:
        print(f"{stage:<14} {what:<{width}}  {value}")
    print(f"\nfigures in {args.out_dir}: curation_returns.png, compression.png, latent_search.png")


if __name__ == "__main__":  # torchrl sets the spawn start method: keep the work in main()
    quiet_torchrl_info()  # TorchRL INFO lines off the output (RL_LOGGING_LEVEL overrides)
    main()
