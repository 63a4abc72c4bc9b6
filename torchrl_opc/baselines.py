"""Deep RL baselines of the Q3 experiment: SAC, TD3 and DDPG from TorchRL (Sec. 5.3, App. E).

:func:`make_baseline_trainer` builds TorchRL's own trainer
(:class:`~torchrl.trainers.algorithms.SACTrainer`, ``TD3Trainer``, and for DDPG
the generic :class:`~torchrl.trainers.Trainer` with its replay-buffer and
target-update hooks) with TorchRL's losses, collector, replay buffer and target
updater, on one of the paper's envs and tasks. The actor has the shape of the
compressed policy: the env's fixed-bound normalizer (:func:`observation_norm`,
an ``ObservationNorm`` on the env), 2 x 32 ELU, ``tanh`` actions; the critics
are ``ValueOperator(MLP(...))``. The deterministic actor is evaluated by
:class:`~torchrl_opc.trainers.evaluation.SeededEvaluationHook` (the mean return
of the seeded evaluation episodes every method's curve is measured on; logged
as ``evaluation_return_mean``, kept in ``trainer.evaluation.curve``).

TorchRL 0.15 marks ``SACTrainer`` and ``TD3Trainer`` as prototypes; they are
used knowingly, and their prototype warning is not repeated here.
"""

from __future__ import annotations

import warnings
from functools import partial
from typing import Literal

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, ObservationNorm, RewardSum, TransformedEnv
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
    ReplayBufferTrainer,
    TargetNetUpdaterHook,
    Trainer,
)
from torchrl.trainers.algorithms import SACTrainer, TD3Trainer
from torchrl.trainers.trainers import DefaultOptimizationStepper

from torchrl_opc._checks import check_positive_int, check_seed
from torchrl_opc._progress import close_bar_at_shutdown, interactive
from torchrl_opc._seeding import derive_seed, init_linear_layers_
from torchrl_opc.envs import make_env
from torchrl_opc.modules import PolicySpec
from torchrl_opc.trainers.evaluation import SeededEvaluationHook

__all__ = [
    "ALGORITHMS",
    "CRITIC_LAYERS",
    "NUM_QVALUE_NETS",
    "make_baseline_trainer",
    "observation_norm",
]

ALGORITHMS = ("sac", "td3", "ddpg")

CRITIC_LAYERS = 2
"""Hidden layers of each critic (the common zoo critic: 2 x ``critic_cells`` ReLU)."""

NUM_QVALUE_NETS = 2
"""Critics of SAC and TD3 (clipped double Q); DDPG has one."""

_ROUNDED_RANDOM_FRAMES = r"init_random_frames \(\d+\) is not exactly a multiple"
_PROTOTYPE_TRAINER = r"(SAC|TD3)Trainer is an experimental/prototype feature"

# keys of the seeds derived from ``seed`` (torchrl_opc._seeding.derive_seed)
_WEIGHTS_SEED, _REPLAY_SEED = 0, 1


def observation_norm(spec: PolicySpec) -> ObservationNorm:
    """The paper policy's fixed normalizer as a TorchRL transform: state bounds onto ``[-1, 1]``.

    Same map as :meth:`~torchrl_opc.modules.PolicySpec.normalize`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_opc.baselines import observation_norm
        >>> from torchrl_opc.modules import PolicySpec
        >>> spec = PolicySpec.for_env("mountain_car")
        >>> bounds = TensorDict(observation=torch.tensor([spec.obs_low, spec.obs_high]))
        >>> observation_norm(spec)(bounds)["observation"].tolist()
        [[-1.0, -1.0], [1.0, 1.0]]
    """
    low, high = torch.tensor(spec.obs_low), torch.tensor(spec.obs_high)
    return ObservationNorm(
        loc=(high + low) / 2,
        scale=(high - low) / 2,
        in_keys=["observation"],
        standard_normal=True,
    )


def _mlp(
    in_features: int,
    out_features: int,
    num_cells: list[int],
    activation_class: type[nn.Module],
    generator: torch.Generator,
) -> MLP:
    """TorchRL's MLP with its weights drawn from ``generator``."""
    mlp = MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=num_cells,
        activation_class=activation_class,
    )
    return init_linear_layers_(mlp, generator)


def _critic(spec: PolicySpec, cells: int, generator: torch.Generator) -> ValueOperator:
    """``Q(s, a)`` on the normalized observation and the action (concatenated by the MLP)."""
    net = _mlp(spec.obs_dim + spec.action_dim, 1, [cells] * CRITIC_LAYERS, nn.ReLU, generator)
    return ValueOperator(net, in_keys=["observation", "action"])


def _ddpg_trainer(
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
    evaluation_episodes: int = 10,
    evaluation_seed: int = 0,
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
        init_random_frames: env steps of random actions before learning
            (TorchRL collects them in whole collections: rounded up to a
            multiple of ``frames_per_batch``).
        batch_size: replay batch size.
        buffer_size: replay buffer capacity.
        lr: Adam learning rate of all networks.
        gamma: discount.
        tau: soft target update coefficient.
        alpha: SAC's fixed entropy coefficient.
        exploration_std: Gaussian action noise of TD3 / DDPG.
        critic_cells: hidden units of the critics.
        eval_interval: collections between evaluations of the deterministic actor
            (and one at the start).
        evaluation_episodes: the seeded evaluation episodes of each evaluation
            (initial states by ``evaluation_seed``: the same for every method).
        evaluation_seed: seed of the evaluation episodes.
        logger: a TorchRL logger (evaluations are logged as ``evaluation_return_mean``).
        seed: seed of the weights (drawn from their own generator), the
            replay sampling and the training env.
        progress_bar: TorchRL's tqdm bar.

    Torch's global RNG is never seeded here, and what building the trainer
    draws from it is drawn in a fork (the caller's RNG is left as it was).
    TorchRL's parts
    draw from it while training (the random initial frames, SAC's action
    samples, TD3 / DDPG exploration noise and TD3's target smoothing): seed it
    (``torch.manual_seed``) before ``trainer.train()`` for a reproducible run,
    as ``sota-implementations/optimization`` does.

    Returns:
        The trainer; ``trainer.train()`` runs it; ``trainer.evaluation.curve``
        is its learning curve (``{"env_steps", "return_mean"}`` points).

    Examples:
        >>> import torch
        >>> from torchrl_opc.baselines import make_baseline_trainer
        >>> _ = torch.manual_seed(0)  # TorchRL's exploration draws from the global RNG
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
    seed = check_seed("seed", seed)
    # TorchRL's Collector (a trial forward of the exploration policy) and the envs draw from
    # torch's global RNG while being built: in a fork, so the caller's RNG is left as it was
    # (nothing they draw there outlives the construction)
    with torch.random.fork_rng(devices=[]):
        weights = torch.Generator().manual_seed(derive_seed(seed, _WEIGHTS_SEED))
        spec = PolicySpec.for_env(env_name)
        env = TransformedEnv(
            make_env(env_name, task, num_envs=1, seed=seed),
            Compose(observation_norm(spec), RewardSum(in_keys=["reward"], out_keys=["reward_sum"])),
        )
        action_spec = env.full_action_spec["action"]
        qvalues = [
            _critic(spec, critic_cells, weights)
            for _ in range(1 if algorithm == "ddpg" else NUM_QVALUE_NETS)
        ]
        hidden = list(spec.hidden)
        if algorithm == "sac":
            actor = ProbabilisticActor(
                TensorDictModule(
                    nn.Sequential(
                        _mlp(spec.obs_dim, 2 * spec.action_dim, hidden, nn.ELU, weights),
                        NormalParamExtractor(),
                    ),
                    in_keys=["observation"],
                    out_keys=["loc", "scale"],
                ),
                in_keys=["loc", "scale"],
                spec=action_spec,
                distribution_class=TanhNormal,
                return_log_prob=True,
            )
            exploration = actor
            loss = SACLoss(
                actor, qvalues, num_qvalue_nets=NUM_QVALUE_NETS, alpha_init=alpha, fixed_alpha=True
            )
            trainer_cls = SACTrainer
        else:
            actor = TensorDictModule(
                nn.Sequential(
                    _mlp(spec.obs_dim, spec.action_dim, hidden, nn.ELU, weights), nn.Tanh()
                ),
                in_keys=["observation"],
                out_keys=["action"],
            )
            noise = AdditiveGaussianModule(
                action_spec, sigma_init=exploration_std, sigma_end=exploration_std
            )
            exploration = TensorDictSequential(actor, noise)
            if algorithm == "td3":
                loss = TD3Loss(
                    actor, qvalues, action_spec=action_spec, num_qvalue_nets=NUM_QVALUE_NETS
                )
                trainer_cls = partial(TD3Trainer, exploration_module=noise)
            else:
                loss = DDPGLoss(actor, qvalues[0])
                trainer_cls = _ddpg_trainer
        loss.make_value_estimator(gamma=gamma)
        with warnings.catch_warnings():  # the rounding is documented above
            warnings.filterwarnings("ignore", _ROUNDED_RANDOM_FRAMES, UserWarning)
            collector = Collector(
                env,
                exploration,
                frames_per_batch=frames_per_batch,
                total_frames=total_frames,
                init_random_frames=init_random_frames,
                auto_register_policy_transforms=False,
            )
        collector.set_seed(seed)
        replay_buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(buffer_size),
            batch_size=batch_size,
            generator=torch.Generator().manual_seed(derive_seed(seed, _REPLAY_SEED)),
        )
        with warnings.catch_warnings():  # chosen knowingly: see the module docstring
            warnings.filterwarnings("ignore", _PROTOTYPE_TRAINER, UserWarning)
            trainer = trainer_cls(
                collector=collector,
                total_frames=total_frames,
                frame_skip=1,
                optim_steps_per_batch=optim_steps_per_batch,
                loss_module=loss,
                optimizer=torch.optim.Adam(loss.parameters(), lr=lr),
                replay_buffer=replay_buffer,
                batch_size=batch_size,
                target_net_updater=SoftUpdate(loss, tau=tau),
                logger=logger,
                log_interval=frames_per_batch - 1,  # log after every collection
                progress_bar=progress_bar and interactive(),  # none in a log file
                log_actions=False,
            )
        close_bar_at_shutdown(trainer)
        episodes = check_positive_int("evaluation_episodes", evaluation_episodes)
        trainer.evaluation = SeededEvaluationHook(
            TransformedEnv(make_env(env_name, task, num_envs=episodes), observation_norm(spec)),
            actor,
            interval=check_positive_int("eval_interval", eval_interval) * frames_per_batch,
            seed=evaluation_seed,
        )
        trainer.evaluation.register(trainer)
    return trainer
