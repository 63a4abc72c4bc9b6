"""
Compose ``OccupancyKLLoss`` into a plain custom TorchRL loop, and judge it by rollouts.
=======================================================================================

The compression stage of the paper (Sec. 4 item 2, App. D, Alg. 1) in a few
lines: a TorchRL replay buffer of policies (their parameters and their stored
trajectories, ``torchrl_opc.data.policy_dataset``), a ``PolicyAutoencoder``,
the occupancy loss and a ``torch.optim`` optimizer. Each sampled mini-batch
reuses one neighbor search (``loss_fn.prepare``) for the ``I`` inner steps,
while the importance weights are recomputed at every step.

The loss value is not the verdict: the reconstructions are rolled out from the
same initial states as the originals (``torchrl_opc.evaluation``), and their
occupancy KL is compared before and after training.

    python examples/occupancy_kl_custom_loop.py

What a healthy run prints (seeds 0, 1, 2 on a 2-core AMD EPYC, 2026-12-25;
~30 s each): the loss very noisy from batch to batch (70 to 2,500 at the
printed iterations: P = 5 policies a batch), the ESS of the 20 trajectory
weights small (1-4), the mean action error (each reconstruction against its
own original) between 0.7 and 1.5 without a clear trend (OPC matches the
*mixture* occupancy of a batch, so it need not fall), and the rollout ``KL
fwd`` of 20 policies: 25.2 -> 15.5, 22.5 -> 14.9 and 21.7 -> 13.0 (untrained
-> after). The untrained numbers do not depend on the CPU; the trained ones
do, since training amplifies last-bit differences (an earlier version on
another machine gave 17.4, 16.3 and 21.7): expect them below the untrained
ones, not these digits. 40 mini-batches of 60 random policies is a short run;
``CompressionTrainer`` at the paper's
scale is what compresses (``sota-implementations/compression``). With the
paper-literal likelihood (``--action-std policy --self-normalized``), the
reconstructed log-stds drift to a bound and the loss stops depending on what
the reconstructions do.

``torchrl_opc.trainers.CompressionTrainer`` is this loop with the paper's
stopping rule, logging, diagnostics and checkpoints. For bit-identical reruns
with more than one torch thread, run the loop under
``torch.use_deterministic_algorithms(True)`` (the trainer does).
"""

import argparse
import tempfile

import torch
from torchrl.data import TensorDictReplayBuffer, TensorStorage

from torchrl_opc._loggers import quiet_torchrl_info
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.data import DistinctRandomSampler, policy_dataset
from torchrl_opc.evaluation import CompressionYardstick
from torchrl_opc.modules import PolicyAutoencoder, PolicyPopulation, PolicySpec
from torchrl_opc.objectives import OccupancyKLLoss


def main() -> None:
    parser = argparse.ArgumentParser(
        description="Compose OccupancyKLLoss into a plain custom TorchRL loop, judged by rollouts."
    )
    parser.add_argument("--env", default="reacher")
    parser.add_argument("--num-policies", type=int, default=60)
    parser.add_argument("--iterations", type=int, default=40)
    parser.add_argument("--inner-steps", type=int, default=5)  # I of Alg. 1
    parser.add_argument("--action-std", default="fixed", choices=["fixed", "original", "policy"])
    parser.add_argument("--self-normalized", action="store_true")  # eq. 1's weights
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    spec = PolicySpec.for_env(args.env)

    # 1. random policies and 4 deterministic trajectories each (a store in a temp dir)
    population = PolicyPopulation.uniform(
        spec, args.num_policies, generator=torch.Generator().manual_seed(args.seed)
    )
    with tempfile.TemporaryDirectory(prefix="opc_tutorial_") as storage_dir:
        store = PolicyPopulationCollector(
            args.env,
            population,
            trajectories_per_policy=4,
            storage_dir=storage_dir,
            seed=args.seed,
            progress=False,
        ).collect()
        data = policy_dataset(population.params, store).to_tensordict()  # into RAM

    # 2. a TorchRL replay buffer of policies: batches of P = 5 distinct ones (Alg. 1)
    buffer = TensorDictReplayBuffer(
        storage=TensorStorage(data),  # the dataset itself, as the buffer's storage
        sampler=DistinctRandomSampler(),
        batch_size=5,
        generator=torch.Generator().manual_seed(args.seed),
    )

    # 3. the autoencoder (standardized with the policies' statistics) and the loss (k = 30)
    autoencoder = PolicyAutoencoder.from_dataset(data["params"], latent_dim=2)
    loss_fn = OccupancyKLLoss(
        autoencoder,
        spec,
        k=30,
        action_std=args.action_std,
        self_normalized=args.self_normalized,
    )
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=3e-3)

    # 4. the yardstick: rollouts of 20 of the policies and of their reconstructions
    yardstick = CompressionYardstick(args.env, data["params"][:20], trajectories_per_policy=2)
    before = yardstick(autoencoder)["kl_forward"].item()

    for iteration in range(args.iterations):
        batch = loss_fn.prepare(buffer.sample())  # neighbors and original likelihoods, once
        for _ in range(args.inner_steps):  # weights re-evaluated at every inner step
            out = loss_fn(batch)
            optimizer.zero_grad()
            out["loss_occupancy_kl"].backward()
            optimizer.step()
        if iteration % 10 == 0:
            print(
                f"iteration {iteration:3d}  loss {out['loss_occupancy_kl'].item():9.3f}  "
                f"ESS {out['effective_sample_size'].item():5.1f}  "
                f"mean action error {out['mean_action_error'].item():.3f}  "
                f"log-std at bound {out['log_std_at_bound'].item():.2f}"
            )
    after = yardstick(autoencoder)["kl_forward"].item()
    print(
        f"rollout KL fwd (originals || reconstructions): {before:.3f} untrained, {after:.3f} after"
    )


if __name__ == "__main__":
    quiet_torchrl_info()  # TorchRL INFO lines off the output (RL_LOGGING_LEVEL overrides)
    main()
