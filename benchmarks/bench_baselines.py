"""Baseline seeds at once: seed-updates per second of S seeds in one computation against one.

Builds :func:`~torchrl_opc.baselines.make_baseline_trainer` for one seed and
for ``--seeds`` seeds at once (hopper ``forward``, batch 256), fills each
seed's replay buffer with one collection, and times the trainer's update (the
loss over all seeds, backward, Adam, the soft target update) at each critic
size, alternating the two in the same run. The ratio is seed-updates/s of the
set over updates/s of one seed.

    python benchmarks/bench_baselines.py
    python benchmarks/bench_baselines.py --algorithm td3 --critic-cells 32 256 --seeds 10
    python benchmarks/bench_baselines.py --gsde            # SAC with App. E's gSDE
"""

import argparse
import time

import torch

from torchrl_opc.baselines import make_baseline_trainer


def updates_per_second(
    algorithm: str, seeds: list[int], cells: int, updates: int, gsde: bool = False
) -> float:
    """Seed-updates per second of one trainer of ``seeds``."""
    trainer = make_baseline_trainer(
        algorithm,
        "hopper",
        "forward",
        total_frames=512,
        frames_per_batch=512,
        init_random_frames=0,
        batch_size=256,
        critic_cells=cells,
        gsde=gsde,
        progress_bar=False,
        seed=seeds if len(seeds) > 1 else seeds[0],
    )
    torch.manual_seed(0)
    batch = next(iter(trainer.collector))
    trainer.replay_buffer.extend(batch)
    loss, optimizer = trainer.loss_module, trainer.optimizer
    updater = trainer._post_optim_ops[0][0]  # TorchRL's target-update hook

    def update() -> None:
        out = loss(trainer.replay_buffer.sample(None))
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        updater()

    for _ in range(3):  # warm-up
        update()
    start = time.perf_counter()
    for _ in range(updates):
        update()
    return len(seeds) * updates / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--algorithm", default="sac", choices=["sac", "td3", "ddpg"])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--critic-cells", type=int, nargs="+", default=[32, 256])
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--gsde", action="store_true", help="SAC with gSDE (App. E)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for cells in args.critic_cells:
        alone, together = [], []
        for _ in range(args.repeats):  # alternated: a busy machine slows both alike
            alone.append(updates_per_second(args.algorithm, [0], cells, args.updates, args.gsde))
            together.append(
                updates_per_second(
                    args.algorithm, list(range(args.seeds)), cells, args.updates, args.gsde
                )
            )
        one, many = max(alone), max(together)
        name = f"{args.algorithm} (gSDE)" if args.gsde else args.algorithm
        print(
            f"{name}, critics 2 x {cells}: one seed {one:.0f} updates/s; "
            f"{args.seeds} seeds at once {many:.0f} seed-updates/s (x{many / one:.1f})"
        )


if __name__ == "__main__":
    main()
