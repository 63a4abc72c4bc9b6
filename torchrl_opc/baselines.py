"""Deep RL baselines of the Q3 experiment: SAC, TD3 and DDPG from TorchRL (Sec. 5.3, App. E).

:func:`make_baseline_trainer` builds TorchRL's own trainer
(:class:`~torchrl.trainers.algorithms.SACTrainer`, ``TD3Trainer``,
``DDPGTrainer``) with TorchRL's losses, collector, replay buffer and target
updater, on one of the paper's envs and tasks, with an actor of the shape of the
compressed policy (the env's fixed-bound normaliser, 2 x 32 ELU, ``tanh``
actions) and the evaluation of the deterministic actor by
:class:`~torchrl.trainers.LogValidationReward` (``total_r_evaluation``: one
episode's return).
"""

from __future__ import annotations

from functools import partial
from typing import Literal

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import ExplorationType, RewardSum, TransformedEnv
from torchrl.modules import (
    MLP,
    AdditiveGaussianModule,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)
from torchrl.objectives import DDPGLoss, SACLoss, SoftUpdate, TD3Loss
from torchrl.record.loggers import Logger
from torchrl.trainers import (
    LogValidationReward,
    ReplayBufferTrainer,
    TargetNetUpdaterHook,
    Trainer,
)
from torchrl.trainers.algorithms import SACTrainer, TD3Trainer
from torchrl.trainers.trainers import DefaultOptimizationStepper

from torchrl_opc._checks import check_positive_int
from torchrl_opc.envs import ENV_CLASSES, make_env
from torchrl_opc.modules import PolicySpec

__all__ = ["ALGORITHMS", "make_baseline_trainer"]

ALGORITHMS = ("sac", "td3", "ddpg")


class _Normalize(nn.Module):
    """The paper policy's fixed normaliser: the env's state bounds onto ``[-1, 1]``."""

    def __init__(self, spec: PolicySpec) -> None:
        super().__init__()
        self.spec = spec

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.spec.normalize(observation)


def _actor_net(spec: PolicySpec, out_features: int) -> nn.Module:
    return nn.Sequential(
        _Normalize(spec),
        MLP(
            in_features=spec.obs_dim,
            out_features=out_features,
            num_cells=list(spec.hidden),
            activation_class=nn.ELU,
        ),
    )


def _critic(spec: PolicySpec, cells: int) -> ValueOperator:
    class _Q(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.norm = _Normalize(spec)
            self.mlp = MLP(
                in_features=spec.obs_dim + spec.action_dim,
                out_features=1,
                num_cells=[cells, cells],
                activation_class=nn.ReLU,
            )

        def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
            return self.mlp(torch.cat([self.norm(observation), action], -1))

    return ValueOperator(_Q(), in_keys=["observation", "action"])


def _DDPGTrainer(
    *,
    replay_buffer: TensorDictReplayBuffer,
    target_net_updater: SoftUpdate,
    log_actions: bool,
    **kwargs,
) -> Trainer:
    """DDPG on TorchRL's generic ``Trainer`` with its replay-buffer and target-update hooks.

    TorchRL 0.15's ``DDPGTrainer`` syncs the collector's policy from the loss's
    actor by parameter names, which fails when the collector's policy is the
    actor followed by an exploration module (its names gain a prefix); here the
    collector runs in this process and shares the actor's parameters, so no
    sync is needed.
    """
    del log_actions
    trainer = Trainer(optimization_stepper=DefaultOptimizationStepper(), **kwargs)
    buffer_hook = ReplayBufferTrainer(replay_buffer, flatten_tensordicts=True, iterate=True)
    trainer.register_op("pre_epoch", buffer_hook.extend)
    trainer.register_op("process_optim_batch", buffer_hook.sample)
    trainer.register_op("post_optim", TargetNetUpdaterHook(target_net_updater))
    return trainer


def make_baseline_trainer(
    algorithm: Literal["sac", "td3", "ddpg"],
    env_name: str,
    task: str,
    *,
    total_frames: int,
    frames_per_batch: int = 32,
    optim_steps_per_batch: int = 32,
    init_random_frames: int = 1000,
    batch_size: int = 256,
    buffer_size: int = 50_000,
    lr: float = 3e-4,
    gamma: float = 0.99,
    tau: float = 0.01,
    alpha: float = 0.1,
    exploration_std: float = 0.5,
    critic_cells: int = 256,
    eval_interval: int = 10,
    logger: Logger | None = None,
    seed: int = 0,
    progress_bar: bool = True,
) -> Trainer:
    """A TorchRL trainer of a deep RL baseline on one of the paper's tasks.

    Defaults follow App. E where it is specific (the APC settings for
    mountain_car and reacher: SAC entropy coefficient 0.1, soft update 0.01,
    train frequency 32 with 32 gradient steps, replay buffer 50,000; DDPG
    exploration noise 0.5 on reacher, 0.75 / 0.65 on mountain_car) and the
    common zoo values elsewhere (Adam 3e-4, batch 256, critics 2 x 256 ReLU).

    Args:
        algorithm: ``"sac"``, ``"td3"`` or ``"ddpg"``.
        env_name: the env.
        task: its task.
        total_frames: env steps of training.
        frames_per_batch: env steps per collection (the train frequency).
        optim_steps_per_batch: gradient steps per collection.
        init_random_frames: env steps of random actions before learning.
        batch_size: replay batch size.
        buffer_size: replay buffer capacity.
        lr: Adam learning rate of all networks.
        gamma: discount.
        tau: soft target update coefficient.
        alpha: SAC's fixed entropy coefficient.
        exploration_std: Gaussian action noise of TD3 / DDPG.
        critic_cells: hidden units of the critics.
        eval_interval: collections between evaluations of the deterministic actor.
        logger: a TorchRL logger (evaluations are logged as ``total_r_evaluation``).
        seed: seed of torch, the env and the collector.
        progress_bar: TorchRL's tqdm bar.

    Returns:
        The trainer; ``trainer.train()`` runs it.

    Examples:
        >>> from torchrl_opc.baselines import make_baseline_trainer
        >>> trainer = make_baseline_trainer(
        ...     "td3", "mountain_car", "standard", total_frames=64, init_random_frames=32,
        ...     batch_size=16, progress_bar=False,
        ... )
        >>> trainer.train()
        >>> trainer.collected_frames
        64
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {algorithm!r}.")
    check_positive_int("total_frames", total_frames)
    torch.manual_seed(seed)
    spec = PolicySpec.for_env(env_name)
    env = TransformedEnv(
        make_env(env_name, task, num_envs=1, seed=seed),
        RewardSum(in_keys=["reward"], out_keys=["reward_sum"]),
    )
    action_spec = env.full_action_spec["action"]
    qvalue = _critic(spec, critic_cells)
    if algorithm == "sac":
        actor = ProbabilisticActor(
            TensorDictModule(
                nn.Sequential(_actor_net(spec, 2 * spec.action_dim), NormalParamExtractor()),
                in_keys=["observation"],
                out_keys=["loc", "scale"],
            ),
            in_keys=["loc", "scale"],
            spec=action_spec,
            distribution_class=TanhNormal,
            return_log_prob=True,
        )
        exploration = actor
        loss = SACLoss(actor, qvalue, num_qvalue_nets=2, alpha_init=alpha, fixed_alpha=True)
        trainer_cls = SACTrainer
    else:
        actor = TensorDictModule(
            nn.Sequential(_actor_net(spec, spec.action_dim), nn.Tanh()),
            in_keys=["observation"],
            out_keys=["action"],
        )
        noise = AdditiveGaussianModule(
            action_spec, sigma_init=exploration_std, sigma_end=exploration_std
        )
        exploration = TensorDictSequential(actor, noise)
        if algorithm == "td3":
            loss = TD3Loss(actor, qvalue, action_spec=action_spec, num_qvalue_nets=2)
            trainer_cls = partial(TD3Trainer, exploration_module=noise)
        else:
            loss = DDPGLoss(actor, qvalue)
            trainer_cls = _DDPGTrainer
    loss.make_value_estimator(gamma=gamma)
    with torch.no_grad():  # materialise lazy shapes before the optimiser sees the parameters
        exploration(env.reset())
    collector = Collector(
        env,
        exploration,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        init_random_frames=init_random_frames,
        auto_register_policy_transforms=False,
    )
    collector.set_seed(seed)
    trainer = trainer_cls(
        collector=collector,
        total_frames=total_frames,
        frame_skip=1,
        optim_steps_per_batch=optim_steps_per_batch,
        loss_module=loss,
        optimizer=torch.optim.Adam(loss.parameters(), lr=lr),
        replay_buffer=TensorDictReplayBuffer(
            storage=LazyTensorStorage(buffer_size), batch_size=batch_size
        ),
        batch_size=batch_size,
        target_net_updater=SoftUpdate(loss, tau=tau),
        logger=logger,
        log_interval=frames_per_batch - 1,
        progress_bar=progress_bar,
        log_actions=False,
    )
    max_steps = ENV_CLASSES[env_name].MAX_STEPS
    LogValidationReward(
        record_interval=eval_interval,
        record_frames=max_steps,
        record_episodes=1,
        policy_exploration=actor,
        environment=TransformedEnv(make_env(env_name, task, num_envs=1, seed=seed + 10_000)),
        exploration_type=ExplorationType.DETERMINISTIC,
    ).register(trainer)
    return trainer
