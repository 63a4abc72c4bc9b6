"""The one learning-curve measurement of every method: seeded deterministic episodes.

Every method's curve (a PGPE search's decoded center, a baseline's
deterministic actor) is the mean return of its current solution acting
deterministically on ``E`` episodes whose initial states are seeded by
:func:`~torchrl_opc.collectors.evaluation_seed` ``(seed, episode)``: the same
states for every method. :class:`~torchrl_opc.collectors.SearchCollector`
runs these episodes for its searches in its own env;
:class:`SeededEvaluationHook` runs them for a TorchRL ``Trainer`` (the
baselines). Evaluation steps are never counted as training steps.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_opc._checks import check_positive_int, check_seed, is_count
from torchrl_opc.collectors.searches import evaluation_seed, next_evaluation

__all__ = ["SeededEvaluationHook", "evaluation_returns"]


def evaluation_returns(
    env: EnvBase, policy: TensorDictModuleBase, seed: int, *, max_steps: int | None = None
) -> torch.Tensor:
    """Return of each evaluation episode, one per slot of ``env``, acting deterministically.

    Slot ``e`` starts from the state seeded by ``evaluation_seed(seed, e)``;
    the episodes run until all have ended (a done slot stays frozen and pays 0).

    Args:
        env: a batched env of ``E`` slots with the task's reward (and the
            transforms the policy expects, e.g. a baseline's observation norm).
        policy: a TorchRL policy; deterministic actions are taken
            (``ExplorationType.DETERMINISTIC``).
        seed: the evaluation seed.
        max_steps: the episode limit (default: the env's ``MAX_STEPS``).

    Returns:
        ``[E]`` float64 returns.

    Examples:
        >>> import torch
        >>> from torchrl_opc.envs import make_env
        >>> from torchrl_opc.modules import PolicyPopulation, PolicySpec
        >>> from torchrl_opc.trainers.evaluation import evaluation_returns
        >>> policy = PolicyPopulation.uniform(
        ...     PolicySpec.for_env("hopper"), 1, generator=torch.Generator().manual_seed(0)
        ... )
        >>> evaluation_returns(make_env("hopper", "forward", num_envs=3), policy, 0).shape
        torch.Size([3])
    """
    episodes = env.batch_size.numel()
    if max_steps is None:  # the env's own limit (a transformed env's base env's)
        max_steps = int(getattr(env, "base_env", env).MAX_STEPS)
    td = env.reset(seeds=[evaluation_seed(seed, e) for e in range(episodes)])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(
            max_steps,
            policy,
            tensordict=td,
            auto_reset=False,
            break_when_any_done=False,
            break_when_all_done=True,
        )
    reward = rollout["next", "reward"].to(torch.float64)
    return reward.reshape(episodes, rollout.shape[-1], -1).sum((-2, -1))


class SeededEvaluationHook(TrainerHookBase):
    """Evaluate a TorchRL trainer's deterministic actor on the shared seeded episodes.

    At the start and each time the trainer's ``collected_frames`` (its
    training env steps) pass a multiple of ``interval``, runs ``episodes``
    evaluation episodes (:func:`evaluation_returns`) and appends
    ``{"env_steps", "return_mean"}`` to :attr:`curve`, logging
    ``evaluation_return_mean``. The evaluation env is its own: its steps are
    not counted.

    Args:
        env: the evaluation env, of ``episodes`` slots, with the task's reward
            and the transforms the actor expects.
        actor: the deterministic actor (or a policy whose deterministic mode is its mean).
        interval: training env steps between evaluations.
        seed: the evaluation seed (the same for every method compared).

    Examples:
        >>> import torch
        >>> from torchrl_opc.baselines import make_baseline_trainer
        >>> _ = torch.manual_seed(0)
        >>> trainer = make_baseline_trainer(
        ...     "ddpg", "mountain_car", "standard", total_frames=64, init_random_frames=32,
        ...     batch_size=16, evaluation_episodes=2, eval_interval=1, progress_bar=False,
        ... )
        >>> trainer.train()
        >>> [point["env_steps"] for point in trainer.evaluation.curve]
        [0, 32, 64]
    """

    def __init__(
        self, env: EnvBase, actor: TensorDictModuleBase, *, interval: int, seed: int = 0
    ) -> None:
        self.env = env
        self.actor = actor
        self.interval = check_positive_int("interval", interval)
        self.seed = check_seed("seed", seed)
        self.curve: list[dict] = []
        self._next = 0
        self._trainer: Trainer | None = None

    def evaluate(self, env_steps: int) -> float:
        """Evaluate now, at ``env_steps`` training steps; the mean return."""
        mean = evaluation_returns(self.env, self.actor, self.seed).mean().item()
        self.curve.append({"env_steps": env_steps, "return_mean": mean})
        self._next = next_evaluation(env_steps, self.interval)
        return mean

    def _at_setup(self) -> None:
        if not self.curve:
            self.evaluate(self._trainer.collected_frames)

    def __call__(self, batch: TensorDictBase) -> dict:
        """Evaluate if due (a ``post_steps_log`` hook); the logged mean return."""
        frames = self._trainer.collected_frames
        if frames < self._next:
            return {}
        return {"evaluation_return_mean": self.evaluate(frames)}

    def state_dict(self) -> dict:
        """The curve so far and the next evaluation's env steps."""
        return {"curve": [dict(point) for point in self.curve], "next": self._next}

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore :meth:`state_dict`."""
        if not isinstance(state_dict, dict) or not is_count(state_dict.get("next")):
            raise ValueError("a SeededEvaluationHook state is {'curve': list, 'next': int}.")
        self.curve = [dict(point) for point in state_dict["curve"]]
        self._next = state_dict["next"]

    def register(self, trainer: Trainer, name: str = "seeded_evaluation") -> None:
        """Evaluate at ``setup`` and, when due, at ``post_steps_log`` of ``trainer``."""
        self._trainer = trainer
        trainer.register_op("setup", self._at_setup)
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)
