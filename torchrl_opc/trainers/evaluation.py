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
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_opc._checks import check_positive_int, check_seed, is_count
from torchrl_opc.collectors.searches import evaluation_seed, next_evaluation
from torchrl_opc.data import MASK_KEY
from torchrl_opc.objectives import episode_returns

__all__ = ["SeededEvaluationHook", "evaluation_returns"]


def _own_episode(done: torch.Tensor) -> torch.Tensor:
    """``[slots, T]`` bool: each slot's own episode, its steps up to and including its first done.

    ``env.rollout(..., break_when_any_done=False, break_when_all_done=True)``
    stops stepping a slot once it is done but keeps writing that slot's
    entries, repeating its last transition (reward included) until every slot
    has ended: summing a slot's rewards over the whole rollout would pay a
    fallen slot its last reward again at every later step.

    Args:
        done: ``[slots, T]`` done flags of a rollout.
    """
    done = done.to(torch.int64)
    return (done.cumsum(1) - done) == 0  # no done at an earlier step


def evaluation_returns(
    env: EnvBase,
    policy: TensorDictModuleBase,
    seed: int,
    *,
    max_steps: int | None = None,
    groups: int = 1,
) -> torch.Tensor:
    """Return of each evaluation episode, one per slot of ``env``, acting deterministically.

    Slot ``e`` starts from the state seeded by ``evaluation_seed(seed, e)``;
    the episodes run until all have ended, and each slot's return counts its
    own episode only (the rollout repeats an ended slot's last transition).
    With ``groups = G``, the ``G * E`` slots are ``G`` blocks of the same ``E``
    episodes (e.g. one block per seed of a seed-stacked actor).

    Args:
        env: a batched env of ``E`` slots with the task's reward (and the
            transforms the policy expects, e.g. a baseline's observation norm).
        policy: a TorchRL policy; deterministic actions are taken
            (``ExplorationType.DETERMINISTIC``).
        seed: the evaluation seed.
        max_steps: the episode limit (default: the env's ``MAX_STEPS``).
        groups: blocks of the same episodes (the slots must divide into them).

    Returns:
        ``[E]`` float64 returns, or ``[G, E]`` with ``groups = G > 1``.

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
    slots = env.batch_size.numel()
    check_positive_int("groups", groups)
    if slots % groups:
        raise ValueError(f"groups must divide the env's {slots} slots, got {groups}.")
    episodes = slots // groups
    if max_steps is None:  # the env's own limit (a transformed env's base env's)
        max_steps = int(getattr(env, "base_env", env).MAX_STEPS)
    td = env.reset(seeds=[evaluation_seed(seed, e) for _ in range(groups) for e in range(episodes)])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(
            max_steps,
            policy,
            tensordict=td,
            auto_reset=False,
            break_when_any_done=False,
            break_when_all_done=True,
        )
    steps = rollout.reshape(slots, -1)
    own = TensorDict(
        {
            ("next", "reward"): steps["next", "reward"].to(torch.float64),
            MASK_KEY: _own_episode(steps["next", "done"].reshape(steps.batch_size)),
        },
        batch_size=steps.batch_size,
    )
    returns, _ = episode_returns(own)
    return returns if groups == 1 else returns.reshape(groups, episodes)


class SeededEvaluationHook(TrainerHookBase):
    """Evaluate a TorchRL trainer's deterministic actor on the shared seeded episodes.

    At the start and each time the trainer's training env steps pass a
    multiple of ``interval``, runs ``episodes`` evaluation episodes
    (:func:`evaluation_returns`) and appends ``{"env_steps", "return_mean"}``
    to :attr:`curve`, logging ``evaluation_return_mean``. The evaluation env is
    its own: its steps are not counted.

    A trainer of ``num_seeds`` seeds at once (its actor stacked over seeds, its
    ``collected_frames`` summed over them) is evaluated seed by seed on the
    same episodes: :attr:`curves` holds one curve per seed, whose env steps are
    each seed's (``collected_frames / num_seeds``); the logged value is the
    mean over seeds.

    Args:
        env: the evaluation env, of ``num_seeds * episodes`` slots, with the
            task's reward and the transforms the actor expects.
        actor: the deterministic actor (or a policy whose deterministic mode is
            its mean); with ``num_seeds > 1`` it acts on ``[num_seeds, episodes]``.
        interval: training env steps (of each seed) between evaluations.
        seed: the evaluation seed (the same for every method compared).
        num_seeds: the seeds the trainer trains at once.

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
        self,
        env: EnvBase,
        actor: TensorDictModuleBase,
        *,
        interval: int,
        seed: int = 0,
        num_seeds: int = 1,
    ) -> None:
        self.env = env
        self.actor = actor
        self.interval = check_positive_int("interval", interval)
        self.seed = check_seed("seed", seed)
        self.num_seeds = check_positive_int("num_seeds", num_seeds)
        self.curves: list[list[dict]] = [[] for _ in range(num_seeds)]
        self._next = 0
        self._trainer: Trainer | None = None

    @property
    def curve(self) -> list[dict]:
        """The learning curve of a one-seed trainer (:attr:`curves` of a seed set)."""
        if self.num_seeds != 1:
            raise AttributeError(f"a hook of {self.num_seeds} seeds has curves[s], not curve.")
        return self.curves[0]

    def evaluate(self, env_steps: int) -> float:
        """Evaluate now, at ``env_steps`` training steps of each seed; the mean over seeds."""
        returns = evaluation_returns(self.env, self.actor, self.seed, groups=self.num_seeds)
        means = returns.reshape(self.num_seeds, -1).mean(-1).tolist()
        for curve, mean in zip(self.curves, means, strict=True):
            curve.append({"env_steps": env_steps, "return_mean": mean})
        self._next = next_evaluation(env_steps, self.interval)
        return sum(means) / len(means)

    def _env_steps(self) -> int:
        return self._trainer.collected_frames // self.num_seeds

    def _at_setup(self) -> None:
        if not self.curves[0]:
            self.evaluate(self._env_steps())

    def __call__(self, batch: TensorDictBase) -> dict:
        """Evaluate if due (a ``post_steps_log`` hook); the logged mean return."""
        env_steps = self._env_steps()
        if env_steps < self._next:
            return {}
        return {"evaluation_return_mean": self.evaluate(env_steps)}

    def state_dict(self) -> dict:
        """The curves so far and the next evaluation's env steps."""
        return {"curves": [[dict(p) for p in curve] for curve in self.curves], "next": self._next}

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore :meth:`state_dict`."""
        if (
            not isinstance(state_dict, dict)
            or not is_count(state_dict.get("next"))
            or not isinstance(state_dict.get("curves"), list)
            or len(state_dict["curves"]) != self.num_seeds
        ):
            raise ValueError(
                f"a SeededEvaluationHook state of {self.num_seeds} seeds is "
                "{'curves': [one list per seed], 'next': int}."
            )
        self.curves = [[dict(p) for p in curve] for curve in state_dict["curves"]]
        self._next = state_dict["next"]

    def register(self, trainer: Trainer, name: str = "seeded_evaluation") -> None:
        """Evaluate at ``setup`` and, when due, at ``post_steps_log`` of ``trainer``."""
        self._trainer = trainer
        trainer.register_op("setup", self._at_setup)
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)
