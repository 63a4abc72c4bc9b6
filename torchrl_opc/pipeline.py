"""The three stages of OPC end to end, each resumable from its work folder.

* :func:`curate`: random policies, one reward-free trajectory each, a score, the
  top fraction (Sec. 4 item 1);
* :func:`compress`: trajectories of the curated policies and an autoencoder
  trained by Alg. 1 (Sec. 4 item 2);
* :func:`optimise`: latent warm start and PGPE on a task (Sec. 4 item 3).

The sota driver ``sota-implementations/pipeline/`` (the README's main command)
calls them in turn; each takes plain arguments, so a script of one's own can
call any of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.record.loggers import Logger

from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import (
    CuratedDataset,
    action_novelty,
    occupancy_uniqueness,
    sample_states,
    select_top,
)
from torchrl_opc.envs import ENV_CLASSES, make_env
from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicyPopulation, PolicySpec
from torchrl_opc.objectives import DEFAULT_BANDWIDTH, ActionKLLoss, OccupancyKLLoss
from torchrl_opc.optim import PGPE
from torchrl_opc.trainers import (
    CompressionTrainer,
    PGPETrainer,
    latent_warm_start,
    policy_dataset,
)

__all__ = ["compress", "compression_loss", "curate", "optimise"]


def curate(
    env_name: str,
    work_dir: str | Path,
    *,
    num_policies: int = 50_000,
    fraction: float = 0.05,
    score: Literal["OPC", "APC"] = "OPC",
    stride: int = 1,
    seed: int = 0,
    progress: bool = True,
) -> CuratedDataset:
    """Stage 1: the top ``fraction`` of ``num_policies`` random policies by ``score``.

    Args:
        env_name: the env.
        work_dir: the trajectory store and the curated dataset go here; a
            finished dataset is loaded instead of recomputed.
        num_policies: random policies drawn (paper: 50,000).
        fraction: the kept fraction (paper: 5 %).
        score: ``"OPC"`` (:func:`~torchrl_opc.curation.occupancy_uniqueness`) or
            ``"APC"`` (:func:`~torchrl_opc.curation.action_novelty`).
        stride: temporal downsampling of the states the OPC score fits.
        seed: seed of the population, the collection and the score.
        progress: progress bars.

    Returns:
        The curated dataset.
    """
    work_dir = Path(work_dir)
    path = work_dir / f"curated_{score}"
    if (path / "meta.json").is_file():
        return CuratedDataset.load(path)
    population = PolicyPopulation.uniform(
        PolicySpec.for_env(env_name), num_policies, generator=torch.Generator().manual_seed(seed)
    )
    store = PolicyPopulationCollector(
        env_name,
        population,
        storage_dir=work_dir / "trajectories",
        seed=seed,
        progress=progress,
    ).collect()
    trajectories = store.trajectories()
    if score == "OPC":
        scores = occupancy_uniqueness(trajectories, stride=stride, seed=seed)["score"]
    elif score == "APC":
        scores = action_novelty(population, sample_states(trajectories, 100, seed=seed))
    else:
        raise ValueError(f"score must be 'OPC' or 'APC', got {score!r}.")
    curated = CuratedDataset.from_scores(population, scores, select_top(scores, fraction), score)
    curated.save(path)
    return curated


def compression_loss(
    name: Literal["occupancy_kl", "action_kl"],
    autoencoder: PolicyAutoencoder,
    spec: PolicySpec,
    **occupancy_kwargs,
) -> OccupancyKLLoss | ActionKLLoss:
    """The compression loss called ``name``: OPC's occupancy KL or APC's action KL.

    Args:
        name: ``"occupancy_kl"`` or ``"action_kl"``.
        autoencoder: the autoencoder the loss trains.
        spec: the policy architecture.
        **occupancy_kwargs: keyword arguments of :class:`OccupancyKLLoss`
            (``k``, ``action_std``, ``bandwidth``, ``particle_stride``); ignored
            by the action loss.
    """
    if name == "occupancy_kl":
        return OccupancyKLLoss(autoencoder, spec, **occupancy_kwargs)
    if name == "action_kl":
        return ActionKLLoss(autoencoder, spec)
    raise ValueError(f"loss must be 'occupancy_kl' or 'action_kl', got {name!r}.")


def compress(
    env_name: str,
    curated: CuratedDataset,
    work_dir: str | Path,
    *,
    loss: Literal["occupancy_kl", "action_kl"] = "occupancy_kl",
    latent_dim: int = 2,
    trajectories_per_policy: int = 20,
    batch_size: int = 5,
    inner_steps: int = 5,
    k: int = 30,
    action_std: str = "fixed",
    bandwidth: float = DEFAULT_BANDWIDTH,
    particle_stride: int = 1,
    lr: float = 1e-3,
    iterations: int | None = None,
    logger: Logger | None = None,
    seed: int = 0,
    progress: bool = True,
) -> tuple[PolicyAutoencoder, TensorDict]:
    """Stage 2: collect trajectories of the curated policies and train an autoencoder (Alg. 1).

    Args:
        env_name: the env.
        curated: the dataset of :func:`curate`.
        work_dir: trajectory store and checkpoint (training resumes from it).
        loss: ``"occupancy_kl"`` (OPC) or ``"action_kl"`` (APC).
        latent_dim: ``k``.
        trajectories_per_policy: paper: 20. Every step is stored: the
            trajectory likelihoods of the occupancy loss sum over all of them.
        batch_size: ``P`` (paper: 5).
        inner_steps: ``I``.
        k: neighbours of the estimator (paper: 30).
        action_std: the likelihood of :class:`OccupancyKLLoss`.
        bandwidth: its kernel std with ``action_std="fixed"``.
        particle_stride: every ``particle_stride``-th valid state is a particle.
        lr: Adam learning rate.
        iterations: ``None`` for the coverage rule.
        logger: a TorchRL logger.
        seed: seed of the collection, the initialisation and the batches.
        progress: progress bars.

    Returns:
        The trained autoencoder and the ``[D, k]`` codes of the dataset (under
        ``"latent"``, with the policies' ``"params"``).
    """
    work_dir = Path(work_dir)
    spec = PolicySpec.for_env(env_name)
    store = PolicyPopulationCollector(
        env_name,
        curated.population(spec),
        trajectories_per_policy=trajectories_per_policy,
        storage_dir=work_dir / "trajectories",
        seed=seed,
        progress=progress,
    ).collect()
    data = policy_dataset(curated.params, store)
    torch.manual_seed(seed)
    autoencoder = PolicyAutoencoder.from_dataset(curated.params, latent_dim=latent_dim)
    CompressionTrainer(
        compression_loss(
            loss,
            autoencoder,
            spec,
            k=k,
            action_std=action_std,
            bandwidth=bandwidth,
            particle_stride=particle_stride,
        ),
        data,
        lr=lr,
        batch_size=batch_size,
        inner_steps=inner_steps,
        iterations=iterations,
        logger=logger,
        checkpoint_path=work_dir / "checkpoint.pt",
        seed=seed,
        progress=progress,
    ).train()
    with torch.no_grad():
        latent = autoencoder.encode(curated.params)
    return autoencoder, TensorDict(params=curated.params, latent=latent, batch_size=[len(latent)])


def optimise(
    env_name: str,
    task: str,
    decoder: nn.Module,
    encoded: torch.Tensor,
    *,
    generations: int = 50,
    popsize: int = 8,
    warm_start_codes: int | None = 40,
    stdev_init: float = 0.1,
    center_lr: float = 0.01,
    stdev_lr: float = 0.05,
    lr_decay: float = 1.0,
    logger: Logger | None = None,
    save_trainer_file: str | Path | None = None,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """Stage 3: latent warm start, then PGPE on ``task`` with TorchRL's Trainer.

    The defaults are the paper's warm-start PGPE settings for mountain_car
    (App. E): centre learning rate 0.01, initial stdev 0.1, stdev learning
    rate 0.05, population 8.

    Args:
        env_name: the env.
        task: the downstream task.
        decoder: the trained autoencoder of :func:`compress` (its decoder is
            used), or any module mapping codes to policy parameters
            (``nn.Identity()`` searches the parameter space: P-PGPE).
        encoded: ``[D, k]`` codes of its dataset: the warm start draws in
            their box, and without a warm start PGPE starts at its centre.
        generations: PGPE generations (one episode per solution each).
        popsize: solutions per generation.
        warm_start_codes: codes of the warm start, or ``None`` to start at the
            centre of the box (plain O-PGPE).
        stdev_init: initial stdev of the hyper-policy.
        center_lr: Adam learning rate of the centre.
        stdev_lr: stdev learning rate.
        lr_decay: exponential decay of both learning rates per generation.
        logger: a TorchRL logger.
        save_trainer_file: checkpoint of the PGPE trainer.
        seed: seed of the warm start, PGPE and the episodes.
        progress: progress bars.

    Returns:
        ``{"warm_start_returns": [S] or None, "warm_start_steps": int, "start": [k],
        "history": list of dicts}``, one history entry per generation run by
        this call, with ``env_steps`` (warm start included), ``fitness_mean``,
        ``fitness_max`` and the centre after the update.
    """
    spec = PolicySpec.for_env(env_name)
    max_steps = ENV_CLASSES[env_name].MAX_STEPS
    actor = LatentDecoderActor(decoder, spec)
    warm_returns, start = None, (encoded.min(0).values + encoded.max(0).values) / 2
    warm_steps = 0
    if warm_start_codes:
        env = make_env(env_name, task, num_envs=warm_start_codes, seed=seed)
        start, _, warm_returns, warm_steps = latent_warm_start(
            actor, env, encoded, max_steps, generator=torch.Generator().manual_seed(seed)
        )
    pgpe = PGPE(
        encoded.shape[1],
        popsize,
        center_init=start,
        stdev_init=stdev_init,
        center_lr=center_lr,
        stdev_lr=stdev_lr,
        lr_decay=lr_decay,
        seed=seed,
    )
    trainer = PGPETrainer(
        pgpe,
        actor,
        make_env(env_name, task, num_envs=popsize, seed=seed),
        generations=generations,
        max_steps=max_steps,
        logger=logger,
        save_trainer_file=save_trainer_file,
        seed=seed,
        progress_bar=progress,
    )
    history = []

    def record(batch) -> None:
        fitness = trainer.loss_module.fitness(batch)[0]
        history.append(
            {
                "env_steps": warm_steps + trainer.episode_steps.env_steps,
                "fitness_mean": fitness.mean().item(),
                "fitness_max": fitness.max().item(),
                "center": pgpe.center.detach().clone(),
            }
        )

    trainer.register_op("post_steps_log", record)
    if save_trainer_file is not None and Path(save_trainer_file).exists():
        trainer.load_from_file(save_trainer_file)
    trainer.train()
    return {
        "warm_start_returns": warm_returns,
        "warm_start_steps": warm_steps,
        "start": start,
        "history": history,
    }
