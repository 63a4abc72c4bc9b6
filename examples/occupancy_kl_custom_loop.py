"""Compose ``OccupancyKLLoss`` into a plain custom TorchRL loop.

The compression stage of the paper (Sec. 4 item 2, App. D, Alg. 1) in a few
lines: a replay buffer of policies (their parameters and their stored
trajectories), a ``PolicyAutoencoder``, the occupancy loss and a ``torch.optim``
optimiser. Each sampled mini-batch reuses one neighbour search for the ``I``
inner steps, while the importance weights are recomputed at every step.

    python examples/occupancy_kl_custom_loop.py

``torchrl_opc.trainers.CompressionTrainer`` is this loop with the paper's
stopping rule, logging and checkpoints.
"""

import argparse
import tempfile

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.modules import PolicyAutoencoder, PolicyPopulation, PolicySpec
from torchrl_opc.objectives import OccupancyKLLoss


def policy_dataset(env_name: str, num_policies: int, trajectories: int, seed: int) -> TensorDict:
    """Random policies and their trajectories, one TensorDict item per policy."""
    spec = PolicySpec.for_env(env_name)
    population = PolicyPopulation.uniform(
        spec, num_policies, generator=torch.Generator().manual_seed(seed)
    )
    store = PolicyPopulationCollector(
        env_name,
        population,
        trajectories_per_policy=trajectories,
        storage_dir=tempfile.mkdtemp(prefix="opc_tutorial_"),
        seed=seed,
        progress=False,
    ).collect()
    steps = store.trajectories()  # [M, n, T]
    return TensorDict(
        params=population.params,
        observation=steps["observation"],
        action=steps["action"],
        mask=steps["mask"],
        batch_size=[num_policies],
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="reacher")
    parser.add_argument("--num-policies", type=int, default=60)
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--inner-steps", type=int, default=5)  # I of Alg. 1
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)

    data = policy_dataset(args.env, args.num_policies, trajectories=4, seed=args.seed)
    train, held_out = data[: args.num_policies - 10], data[args.num_policies - 10 :]

    # 1. a TorchRL replay buffer of policies: batches of P = 5, sampled uniformly
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(len(train)), batch_size=5)
    buffer.extend(train)

    # 2. the autoencoder (standardised with the training policies' statistics) and the loss
    spec = PolicySpec.for_env(args.env)
    autoencoder = PolicyAutoencoder.from_dataset(train["params"], latent_dim=2)
    loss_fn = OccupancyKLLoss(autoencoder, spec, k=10)
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=1e-3)

    def held_out_loss() -> float:
        batch = held_out[:5].clone()
        with torch.no_grad():
            return loss_fn(batch)["loss_occupancy_kl"].item()

    before = held_out_loss()
    for iteration in range(args.iterations):
        batch = buffer.sample()
        batch = loss_fn.prepare(batch)  # the neighbour search, once per batch
        for _ in range(args.inner_steps):  # weights re-evaluated at every inner step
            out = loss_fn(batch)
            optimizer.zero_grad()
            out["loss_occupancy_kl"].backward()
            optimizer.step()
        if iteration % 10 == 0:
            print(
                f"iteration {iteration:3d}  loss {out['loss_occupancy_kl'].item():.4f}  "
                f"ESS {out['effective_sample_size'].item():.1f}"
            )
    after = held_out_loss()
    print(f"held-out occupancy KL: {before:.4f} before training, {after:.4f} after")


if __name__ == "__main__":
    main()
