"""A TorchRL collector of population-based search: one episode per env slot per batch."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Mapping

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import BaseCollector
from torchrl.envs import EnvBase

from torchrl_opc._checks import check_positive_int, is_count
from torchrl_opc.collectors._contract import record_batch, update_local_policy
from torchrl_opc.collectors.rollouts import rollout_population
from torchrl_opc.data.trajectory_store import MASK_KEY
from torchrl_opc.modules.latent_actor import LatentDecoderActor

__all__ = ["GenerationCollector"]


class GenerationCollector(BaseCollector):
    """Each batch is one generation: every env slot runs one episode from a reset.

    TorchRL's :class:`~torchrl.collectors.Collector` fills fixed-size batches and
    resets ended episodes, so a generation of PGPE (one episode per solution)
    would keep stepping slots whose episode is over; here
    :func:`~torchrl_opc.collectors.rollout_population` stops a generation when
    all its episodes have ended and stops evaluating the solutions whose slots
    have all ended (random Hopper policies fall after a median of 9 steps). The
    policy is called as a TorchRL module on the acting slots' ``"observation"``
    and ``"policy_id"``: PGPE's is the
    :class:`~torchrl_opc.modules.LatentDecoderActor` whose codes a trainer hook
    replaces between batches (deterministic by default: the paper deploys the
    mean action; a stochastic one samples), and any actor with these keys works.

    Batches are ``[slots, max_steps]`` TensorDicts with ``("next", "reward")``
    and TorchRL's ``("collector", "mask")`` (valid steps, zero-padded after
    each episode), so that TorchRL's ``Trainer`` counts the valid steps as
    frames.

    Args:
        env: a batched env whose ended slots stay frozen until reset (every env
            of :func:`~torchrl_opc.envs.make_env`).
        policy: the actor: a :class:`~torchrl_opc.modules.LatentDecoderActor`,
            a :class:`~torchrl_opc.modules.PolicyPopulation`, or any
            TensorDictModule reading ``"observation"`` and ``"policy_id"``.

    Keyword Args:
        max_steps: the env's episode limit.
        generations: batches to yield.
        num_policies: the policies a generation evaluates (the env's slots are
            split evenly among them); read from the actor's population if ``None``.

    Examples:
        >>> import torch
        >>> from torchrl_opc.collectors import GenerationCollector
        >>> from torchrl_opc.envs import make_env
        >>> from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicySpec
        >>> spec = PolicySpec.for_env("hopper")
        >>> ae = PolicyAutoencoder(spec.num_params, 3)
        >>> actor = LatentDecoderActor(ae, spec, torch.zeros(4, 3))  # 4 codes
        >>> env = make_env("hopper", "forward", num_envs=4, seed=0)
        >>> collector = GenerationCollector(env, actor, max_steps=1000, generations=2)
        >>> batches = list(collector)
        >>> len(batches), batches[0].shape[0], bool(batches[0]["collector", "mask"][:, 0].all())
        (2, 4, True)
    """

    def __init__(
        self,
        env: EnvBase,
        policy: TensorDictModuleBase,
        *,
        max_steps: int,
        generations: int,
        num_policies: int | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(env, EnvBase):
            raise TypeError(f"env must be a torchrl EnvBase, got {type(env).__name__}.")
        if not isinstance(policy, TensorDictModuleBase):
            raise TypeError(
                f"policy must be a TensorDictModule (e.g. a LatentDecoderActor), got "
                f"{type(policy).__name__}."
            )
        if num_policies is not None:
            check_positive_int("num_policies", num_policies)
        self.env = env
        self.policy = policy
        self.num_policies = num_policies
        self.max_steps = check_positive_int("max_steps", max_steps)
        self.generations = check_positive_int("generations", generations)
        self.generation = 0
        self.init_random_frames = 0
        # TorchRL's contract: a batch is at most slots x max_steps frames; it ends by generations
        self.frames_per_batch = env.batch_size.numel() * self.max_steps
        self.total_frames = -1
        self._static_seed: int | None = None
        self._frames, self._iter = 0, -1  # what TorchRL's stats() reports: frames, batches - 1

    def iterator(self) -> Iterator[TensorDictBase]:
        """Yield the remaining generations."""
        while self.generation < self.generations:
            if isinstance(self.policy, LatentDecoderActor) and self.policy.population is None:
                raise RuntimeError("the policy has no codes: call policy.set_latent first.")
            if self._static_seed is not None:  # every generation from the same initial states
                self.env.set_seed(self._static_seed)
            data = rollout_population(
                self.env,
                self.policy,
                self.max_steps,
                num_policies=self.num_policies,
                keep_reward=True,
            )
            self.generation += 1
            record_batch(self, int(data[MASK_KEY].sum()), data.shape[0])
            yield data

    def __len__(self) -> int:
        """Generations left to collect."""
        return self.generations - self.generation

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Seed the env's initial states (the next generation starts from them).

        With ``static_seed``, every later generation starts from the same
        initial states too (the env is seeded again before each one).
        """
        self.env.set_seed(seed)
        self._static_seed = seed if static_seed else None
        return seed

    def _maybe_fallback_update(self, policy_or_weights=None, *, model_id=None) -> None:
        """``update_policy_weights_``: the policy acts in this process (None: nothing to do)."""
        update_local_policy(self.policy, policy_or_weights)

    def state_dict(self) -> OrderedDict:
        """Generations collected so far."""
        return OrderedDict(generation=self.generation)

    @staticmethod
    def state_problem(state: object) -> str | None:
        """What a :meth:`state_dict` looks like, if ``state`` is not one; else ``None``."""
        if isinstance(state, Mapping) and is_count(state.get("generation")):
            return None
        return "{'generation': int}"

    def load_state_dict(self, state_dict: OrderedDict) -> None:
        """Restore :meth:`state_dict`.

        Raises:
            ValueError: if ``state_dict`` is not such a state.
        """
        problem = self.state_problem(state_dict)
        if problem is not None:
            raise ValueError(f"not a GenerationCollector state: expected {problem}.")
        self.generation = state_dict["generation"]

    def shutdown(
        self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True
    ) -> None:
        """Close the env with ``close_env``, as TorchRL's collectors do."""
        if close_env and not self.env.is_closed:
            self.env.close()
