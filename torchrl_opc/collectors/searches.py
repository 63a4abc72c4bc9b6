"""Many PGPE searches in one batched env, kept full (continuous batching over searches).

A :class:`Search` is one PGPE run: its optimizer, its task, its decoder (a
latent space, or none for P-PGPE) and its budget of env steps.
:class:`SearchCollector` runs any number of them in one batched env: a slot
whose episode ends starts the next pending episode of any search, and a search
asks its next generation as soon as its own episodes have ended, not when every
search's have. Each episode's initial state is seeded by ``(search seed,
generation, episode)`` and the policies act through the row-wise product of
:class:`~torchrl_opc.modules.PolicyPopulation` (a row's action does not depend
on the batch), so a search's generations, fitnesses and learning curve are the
same floats whether it runs alone or among any others, in any number of slots.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import torch
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase
from torchrl.collectors import BaseCollector
from torchrl.envs.utils import step_mdp

from torchrl_opc._checks import check_positive_int, check_seed, is_count
from torchrl_opc._seeding import derive_seed
from torchrl_opc._threads import loop_threads
from torchrl_opc.collectors._contract import record_batch
from torchrl_opc.collectors.rollouts import DONE_KEYS
from torchrl_opc.data.trajectory_store import MASK_KEY
from torchrl_opc.envs import ENV_CLASSES, check_env_name, check_task, make_env, task_reward
from torchrl_opc.modules._decoding import decode_codes
from torchrl_opc.modules.policy import PolicyPopulation, PolicySpec
from torchrl_opc.optim.pgpe import PGPE

__all__ = ["EVALUATION", "TRAINING", "Search", "SearchCollector", "evaluation_seed"]

TRAINING, EVALUATION = 0, 1  # what an episode is for (evaluation steps are not counted)
_EVALUATION_STREAM = 1  # derive_seed's first key of evaluation episodes (0: training)


def evaluation_seed(seed: int, episode: int) -> int:
    """Seed of evaluation episode ``episode``: the same for every method and search."""
    return derive_seed(seed, _EVALUATION_STREAM, episode)


def next_evaluation(env_steps: int, interval: int) -> int:
    """The training env steps of the next evaluation after one at ``env_steps``.

    Examples:
        >>> from torchrl_opc.collectors.searches import next_evaluation
        >>> next_evaluation(0, 500), next_evaluation(730, 500)
        (500, 1000)
    """
    return (env_steps // interval + 1) * interval


@dataclass
class Search:
    """One PGPE search of a :class:`SearchCollector`.

    Args:
        pgpe: the optimizer; its codes are decoded into policies by ``decoder``.
        task: the task it maximizes (scored from each step's transition with
            :func:`~torchrl_opc.envs.task_reward`).
        env_steps: budget: the search asks no new generation once it has used
            this many training env steps (its last generation may run past it).
        decoder: codes ``[n, dim]`` to flat policy parameters ``[n, P]`` (e.g.
            a :class:`~torchrl_opc.modules.PolicyAutoencoder`'s ``decode``), or
            ``None`` when the codes are the parameters (P-PGPE).
        seed: seed of its training episodes: episode ``e`` of generation ``g``
            starts from the state seeded by ``(seed, 0, g, e)``.
        episodes_per_solution: episodes per solution; its fitness is their mean return.
        env_steps_used: training env steps already spent (e.g. by a warm
            start, which counts), added to its count.

    Examples:
        >>> from torchrl_opc.collectors import Search
        >>> from torchrl_opc.optim import PGPE
        >>> Search(PGPE(2, 8), "standard", env_steps=5_000).episodes_per_solution
        1
    """

    pgpe: PGPE
    task: str
    env_steps: int
    decoder: Callable[[torch.Tensor], torch.Tensor] | None = None
    seed: int = 0
    episodes_per_solution: int = 1
    env_steps_used: int = 0
    # filled in as the search runs
    curve: list[dict] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.pgpe, PGPE):
            raise TypeError(f"pgpe must be a PGPE, got {type(self.pgpe).__name__}.")
        check_positive_int("env_steps", self.env_steps)
        if self.decoder is not None and not callable(self.decoder):
            raise TypeError(f"decoder must be callable or None, got {type(self.decoder)}.")
        check_seed("seed", self.seed)
        check_positive_int("episodes_per_solution", self.episodes_per_solution)
        if (
            isinstance(self.env_steps_used, bool)
            or not isinstance(self.env_steps_used, int)
            or self.env_steps_used < 0
        ):
            raise ValueError(f"env_steps_used must be an int >= 0, got {self.env_steps_used!r}.")

    @property
    def done(self) -> bool:
        """Whether the budget is spent."""
        return self.env_steps_used >= self.env_steps

    def decode(self, codes: torch.Tensor) -> torch.Tensor:
        """Flat policy parameters ``[n, P]`` of ``codes [n, dim]``.

        A decoder of a module on another device decodes there; the parameters come
        back to the codes' device.
        """
        if self.decoder is None:
            return codes
        return decode_codes(self.decoder, codes)


class SearchCollector(BaseCollector):
    """A TorchRL collector running many PGPE searches in one batched env, kept full.

    Every batch is the generations that ended since the last one: a
    ``[K]`` TensorDict with ``"search"`` (each generation's search index),
    ``"generation"``, ``"fitness"`` (``[K, popsize]``, the mean return of
    each solution's episodes, in the order of its ``ask()``), ``"returns"``
    and ``"lengths"`` (``[K, popsize, episodes_per_solution]``),
    ``"env_steps"`` (the search's training env steps after it) and TorchRL's
    ``("collector", "mask")`` of the valid steps (``[K, E, max_steps]``, each
    generation's episodes flattened, padded to the batch's most episodes ``E``).
    Searches of other popsizes or episodes per solution ending together give a
    lazy stack: row ``k`` holds generation ``k``'s own shapes (``batch[k]``). The consumer
    tells each of these searches its fitnesses (``search.pgpe.tell``, or a
    :class:`~torchrl_opc.trainers.PGPESearchTrainer` step) before asking for
    the next batch: the collector then queues each one's next generation
    (``pgpe.ask()``), unless its budget is spent. Collection ends when every
    search's budget is spent and its last generation has been yielded.

    Learning curves, the one measurement of every method: with
    ``evaluation_episodes > 0``, the decoded center of each search acts
    deterministically on ``evaluation_episodes`` episodes, seeded by
    :func:`evaluation_seed` (the same initial states for every search and
    method), at the start and each time its training env steps pass a multiple
    of ``evaluation_interval``; these episodes run in the same env, are not
    counted, and each appends ``{"env_steps", "generation", "return_mean",
    "population_return_mean"}`` to the search's ``curve`` (the population's
    mean fitness of the generation that ended there beside the center's
    return; ``nan`` at the start).

    Args:
        env_name: an env name of :func:`~torchrl_opc.envs.make_env`; one env of
            ``num_slots`` slots, reward-free, runs every search's episodes.
        searches: the searches (their tasks, decoders, dims and budgets may differ).

    Keyword Args:
        num_slots: env slots (default: every search's generation at once).
        evaluation_episodes: episodes per evaluation of a center (0: none).
        evaluation_interval: training env steps between evaluations.
        evaluation_seed: seed of the evaluation episodes.
        num_threads: native threads of a MuJoCo env (default: the CPUs available).

    Examples:
        >>> import torch
        >>> from torchrl_opc.collectors import Search, SearchCollector
        >>> from torchrl_opc.modules import PolicyAutoencoder, PolicySpec
        >>> from torchrl_opc.optim import PGPE
        >>> spec = PolicySpec.for_env("hopper")
        >>> ae = PolicyAutoencoder(spec.num_params, 2)
        >>> searches = [
        ...     Search(PGPE(2, 4, seed=s), task, env_steps=200, decoder=ae.decode, seed=s)
        ...     for s, task in enumerate(["forward", "backward"])
        ... ]
        >>> collector = SearchCollector("hopper", searches, num_slots=6)
        >>> for batch in collector:
        ...     for k, s in enumerate(batch["search"].tolist()):
        ...         searches[s].pgpe.tell(batch["fitness"][k])
        >>> all(search.done for search in searches)
        True
    """

    def __init__(
        self,
        env_name: str,
        searches: Sequence[Search],
        *,
        num_slots: int | None = None,
        evaluation_episodes: int = 0,
        evaluation_interval: int = 1,
        evaluation_seed: int = 0,
        num_threads: int | None = None,
    ) -> None:
        super().__init__()
        self.env_name = check_env_name(env_name)
        if isinstance(searches, Search) or not all(isinstance(s, Search) for s in searches):
            raise TypeError("searches must be a sequence of Search.")
        if not len(searches):
            raise ValueError("searches must hold at least one Search, got none.")
        for search in searches:
            check_task(env_name, search.task)
            if search.task is None:
                raise ValueError(f"every search needs a task of {env_name!r}, got None.")
        self.searches = list(searches)
        self.spec = PolicySpec.for_env(env_name)
        if num_slots is None:
            num_slots = sum(s.pgpe.popsize * s.episodes_per_solution for s in self.searches)
        self.num_slots = check_positive_int("num_slots", num_slots)
        if (
            isinstance(evaluation_episodes, bool)
            or not isinstance(evaluation_episodes, int)
            or evaluation_episodes < 0
        ):
            raise ValueError(
                f"evaluation_episodes must be an int >= 0, got {evaluation_episodes!r}."
            )
        self.evaluation_episodes = evaluation_episodes
        self.evaluation_interval = check_positive_int("evaluation_interval", evaluation_interval)
        self.evaluation_seed = check_seed("evaluation_seed", evaluation_seed)
        self.num_threads = num_threads
        self.max_steps = int(ENV_CLASSES[self.env_name].MAX_STEPS)
        # each search's task, as an index into the distinct tasks (scored task by task)
        self._tasks = sorted({search.task for search in self.searches})
        self._search_task = torch.tensor([self._tasks.index(s.task) for s in self.searches])
        self.init_random_frames = 0
        self._env = None
        self._resumed: dict | None = None
        self.total_frames = -1  # TorchRL's contract: it ends by the searches' budgets
        self._frames, self._iter = 0, -1  # what TorchRL's stats() reports: frames, batches - 1
        self._reset_run()

    # ------------------------------------------------------------------ the run's state
    def _reset_run(self) -> None:
        """An empty queue and per-generation accumulators."""
        # an episode: (search, generation, kind, row, seed); a batch of episodes: its first three
        self._queue: deque[tuple[int, int, int, int, int]] = deque()
        # per batch of episodes: their params, returns and lengths, how many are running
        self._params: dict[tuple[int, int, int], torch.Tensor] = {}
        self._returns: dict[tuple[int, int, int], torch.Tensor] = {}
        self._lengths: dict[tuple[int, int, int], torch.Tensor] = {}
        self._left: dict[tuple[int, int, int], int] = {}
        self._asked: dict[int, int] = {}  # search -> the generation it runs
        self._next_evaluation: dict[int, int] = {}
        self._evaluated: dict[tuple[int, int], dict] = {}  # an evaluation's curve point
        self._ended: list[int] = []  # searches whose generation ended, not yet yielded
        self._yielded: list[tuple[int, int, float]] = []  # the last batch's (search, generation,
        # population mean fitness)

    def _open_slots(self) -> None:
        """The env and its slots: as many as the queue's first episodes (or ``num_slots``)."""
        n = min(self.num_slots, len(self._queue))
        self._env = make_env(self.env_name, num_envs=n, num_threads=self.num_threads)
        self._slot_search = torch.full((n,), -1, dtype=torch.int64)  # -1: a free slot
        self._slot_episode: list[tuple[int, int, int, int]] = [(-1, -1, -1, -1)] * n
        self._slot_return = torch.zeros(n, dtype=torch.float64)
        self._slot_length = torch.zeros(n, dtype=torch.int64)
        self._slot_params = torch.zeros(n, self.spec.num_params)
        self._td = None
        self._start(torch.ones(n, dtype=torch.bool))

    def _ask(self, index: int) -> None:
        """Queue search ``index``'s next generation."""
        search = self.searches[index]
        generation = search.pgpe.generation
        codes = search.pgpe.ask()
        episodes = search.episodes_per_solution
        params = search.decode(codes).to(torch.float32)
        if params.shape != (search.pgpe.popsize, self.spec.num_params):
            raise ValueError(
                f"search {index}'s decoder must give [{search.pgpe.popsize}, "
                f"{self.spec.num_params}] parameters of {self.env_name!r} policies, "
                f"got {list(params.shape)}."
            )
        key = (index, generation, TRAINING)
        self._open(key, params.repeat_interleave(episodes, dim=0))
        self._asked[index] = generation
        for row in range(search.pgpe.popsize * episodes):
            self._queue.append((*key, row, derive_seed(search.seed, 0, generation, row)))

    def _open(self, key: tuple[int, int, int], params: torch.Tensor) -> None:
        """Accumulators of a batch of episodes, one per row of ``params``."""
        self._params[key] = params
        self._returns[key] = torch.zeros(len(params), dtype=torch.float64)
        self._lengths[key] = torch.zeros(len(params), dtype=torch.int64)
        self._left[key] = len(params)

    def _evaluate(
        self,
        index: int,
        population_return_mean: float | None = None,
        *,
        point: dict | None = None,
    ) -> None:
        """Queue the evaluation of search ``index``'s decoded center (before its training).

        ``point``: a resumed evaluation's curve point (its center included).
        """
        search = self.searches[index]
        if point is None:  # a new evaluation (a resumed one keeps the schedule it was saved with)
            point = {
                "env_steps": search.env_steps_used,
                "generation": search.pgpe.generation,
                "population_return_mean": population_return_mean,
                "center": search.pgpe.center.detach().clone(),
            }
            self._next_evaluation[index] = next_evaluation(
                search.env_steps_used, self.evaluation_interval
            )
        key = (index, point["generation"], EVALUATION)
        self._evaluated[key[:2]] = point
        params = search.decode(point["center"][None]).to(torch.float32)
        self._open(key, params.expand(self.evaluation_episodes, -1))
        self._queue.extendleft(  # first in line: a curve point is not held up by training
            (*key, row, evaluation_seed(self.evaluation_seed, row))
            for row in reversed(range(self.evaluation_episodes))
        )

    def _start(self, free: torch.Tensor) -> None:
        """Start queued episodes in the ``free`` slots."""
        slots = free.nonzero().squeeze(-1)[: len(self._queue)]
        if not len(slots):
            return
        started = [self._queue.popleft() for _ in range(len(slots))]
        seeds = [episode[-1] for episode in started]
        self._slot_return[slots] = 0
        self._slot_length[slots] = 0
        for slot, (*key, row, _) in zip(slots.tolist(), started, strict=True):
            self._slot_search[slot] = key[0]
            self._slot_episode[slot] = (*key, row)
            self._slot_params[slot] = self._params[tuple(key)][row]
        if self._td is None:  # the first reset, of every slot
            self._td = self._env.reset(seeds=seeds)
            return
        reset = torch.zeros_like(free)
        reset[slots] = True
        request = self._td.select(*DONE_KEYS).set("_reset", reset.unsqueeze(-1))
        self._td[slots] = self._env.reset(request, seeds=seeds)[slots].exclude("_reset")

    def _step(self) -> None:
        """One env step of every live slot; finished episodes are booked."""
        live = self._slot_search >= 0
        acting = live.nonzero().squeeze(-1)
        td = self._td
        action = self._env.full_action_spec[self._env.action_key].zero()
        policies = PolicyPopulation(self.spec, self._slot_params[acting])
        obs = td["observation"][acting].reshape(len(acting), 1, -1)
        with torch.no_grad():
            action[acting] = policies.mean_action(obs, rowwise=True).reshape(len(acting), -1)
        td.set(self._env.action_key, action)
        td = self._env.step(td)
        transitions = td[acting]
        reward = torch.zeros(len(acting), dtype=torch.float64)
        task_of = self._search_task[self._slot_search[acting]]
        for task in task_of.unique().tolist():
            mask = task_of == task
            reward[mask] = (
                task_reward(self.env_name, self._tasks[task], transitions[mask])
                .reshape(-1)
                .double()
            )
        self._slot_return[acting] += reward
        self._slot_length[acting] += 1
        ended = live & td["next", "done"].reshape(-1)
        for slot in ended.nonzero().squeeze(-1).tolist():
            self._book(slot)
        self._td = step_mdp(td, keep_other=False)
        self._start(self._slot_search < 0)

    def _book(self, slot: int) -> None:
        """Record the episode ended in ``slot``; a search whose generation ended is due."""
        *key, row = self._slot_episode[slot]
        key = tuple(key)
        self._returns[key][row] = self._slot_return[slot]
        self._lengths[key][row] = self._slot_length[slot]
        self._slot_search[slot] = -1
        self._left[key] -= 1
        if self._left[key]:
            return
        index, _, kind = key
        search = self.searches[index]
        if kind == EVALUATION:
            returns = self._returns.pop(key)
            del self._params[key], self._lengths[key], self._left[key]
            point = self._evaluated.pop(key[:2])
            del point["center"]
            search.curve.append({**point, "return_mean": returns.mean().item()})
            return
        search.env_steps_used += int(self._lengths[key].sum())
        self._ended.append(index)

    # ------------------------------------------------------------------ TorchRL's collector API
    def iterator(self) -> Iterator[TensorDictBase]:
        """Yield the generations that ended since the last batch, until every budget is spent."""
        self._reset_run()
        resumed, self._resumed = self._resumed, None
        if resumed is None:  # a fresh run: every center evaluated at the start
            for index in range(len(self.searches)):
                if self.evaluation_episodes:
                    self._evaluate(index, None)
        else:  # resumed at a batch boundary: what was running then runs again
            self._next_evaluation = dict(enumerate(resumed["next_evaluation"]))
            self._yielded = [tuple(item) for item in resumed["yielded"]]
            for point in resumed["evaluations"]:
                point = dict(point)
                self._evaluate(point.pop("search"), point=point)
        yielded = {index for index, *_ in self._yielded}
        for index, search in enumerate(self.searches):
            if not search.done and index not in yielded:
                self._ask(index)  # a pending generation is asked again: the same one
        if not self._queue and not self._yielded:
            return
        with loop_threads():
            try:
                while True:
                    self._continue_yielded()
                    if self._env is None:  # opened once there are episodes to run
                        if not self._queue:  # resumed after the last batch: nothing left
                            return
                        self._open_slots()
                    self._start(self._slot_search < 0)
                    while not self._ended and (self._queue or (self._slot_search >= 0).any()):
                        self._step()
                    if not self._ended:
                        return
                    yield self._batch()
            finally:
                if self._env is not None:
                    self._env.close()
                    self._env = None

    def _batch(self) -> TensorDictBase:
        """The ended generations as a ``[K]`` TensorDict (in the order they ended)."""
        ended, self._ended = self._ended, []
        rows = []
        for index in ended:
            search, key = self.searches[index], (index, self._asked[index], TRAINING)
            returns = self._returns.pop(key).view(search.pgpe.popsize, -1)
            lengths = self._lengths.pop(key).view(search.pgpe.popsize, -1)
            del self._params[key], self._left[key]
            rows.append((index, key[1], returns, lengths, search.env_steps_used))
        self._yielded = [(r[0], r[1], r[2].mean(-1).mean().item()) for r in rows]
        record_batch(self, sum(int(r[3].sum()) for r in rows), sum(r[3].numel() for r in rows))
        episodes = max(r[3].numel() for r in rows)  # the most episodes of one generation
        generations = [
            TensorDict(
                {
                    "search": torch.tensor(index),
                    "generation": torch.tensor(generation),
                    "fitness": returns.mean(-1).float(),
                    "returns": returns,
                    "lengths": lengths,
                    "env_steps": torch.tensor(env_steps),
                    MASK_KEY: self._valid_steps(lengths, episodes),
                }
            )
            for index, generation, returns, lengths, env_steps in rows
        ]
        if len({generation["returns"].shape for generation in generations}) == 1:
            return torch.stack(generations)  # dense
        # searches of other popsizes or episodes per solution: row k is generation k's own
        return LazyStackedTensorDict.lazy_stack(generations)

    def _valid_steps(self, lengths: torch.Tensor, episodes: int) -> torch.Tensor:
        """TorchRL's ``("collector", "mask")`` of episodes of ``lengths``: ``[episodes, T]``.

        The generation's episodes flattened (in ``lengths``' order) and padded with
        invalid ones to the batch's ``episodes``, so every generation's mask has one
        shape and TorchRL counts a batch's frames, a lazy stack's too.
        """
        mask = torch.arange(self.max_steps) < lengths.reshape(-1, 1)
        return torch.cat([mask, mask.new_zeros(episodes - len(mask), self.max_steps)])

    def _continue_yielded(self) -> None:
        """Queue the next generation (and evaluation) of each search of the last batch."""
        yielded, self._yielded = self._yielded, []
        for index, generation, population_return_mean in yielded:
            search = self.searches[index]
            if search.pgpe.generation != generation + 1:
                raise RuntimeError(
                    f"search {index} was not told the fitnesses of its generation {generation} "
                    "before the next batch: call searches[i].pgpe.tell(batch['fitness'][k]) "
                    "for every generation of a batch first."
                )
            due = self.evaluation_episodes and (
                search.done or search.env_steps_used >= self._next_evaluation[index]
            )
            if due:
                self._evaluate(index, population_return_mean)
            if not search.done:
                self._ask(index)

    def __len__(self) -> int:
        """Unknown in advance: the searches end by env steps."""
        raise TypeError("a SearchCollector ends by the searches' env-step budgets.")

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """The searches' own seeds set their episodes; nothing to seed here.

        Raises:
            ValueError: with ``static_seed``: each episode is seeded by its
                search, generation and index, none is reused.
        """
        if static_seed:
            raise ValueError(
                "static_seed=True is not supported: each episode is seeded by its search, "
                "generation and index (Search.seed), none is reused."
            )
        return seed

    def _maybe_fallback_update(self, policy_or_weights=None, *, model_id=None) -> None:
        """``update_policy_weights_``: nothing to sync, the searches' decoders act here.

        Raises:
            TypeError: if weights are given: a search's policies are its decoded
                codes, set by its optimizer, not weights to load.
        """
        if policy_or_weights is not None:
            raise TypeError(
                "a SearchCollector has no policy weights to update: its policies are its "
                "searches' decoded codes (update the searches' PGPE or decoders instead)."
            )

    def state_dict(self) -> OrderedDict:
        """What a resumed collection needs beside the optimizers (which save themselves).

        Each search's env steps and curve, the evaluations running (their
        centers and curve points), when each search is next evaluated, and the
        generations of the last batch (told, not yet continued). Taken between
        batches, it resumes exactly: the generations running now run again.
        """
        return OrderedDict(
            searches=[
                {"env_steps_used": s.env_steps_used, "curve": [dict(p) for p in s.curve]}
                for s in self.searches
            ],
            next_evaluation=[self._next_evaluation.get(i, 0) for i in range(len(self.searches))],
            evaluations=[
                {"search": index, **point} for (index, _), point in self._evaluated.items()
            ],
            yielded=[list(item) for item in self._yielded],
        )

    def state_problem(self, state: object) -> str | None:
        """What a :meth:`state_dict` of these searches looks like, if ``state`` is not one.

        ``None`` when ``state`` is one.
        """
        count = len(self.searches)
        if not isinstance(state, Mapping) or set(state) != {
            "searches",
            "next_evaluation",
            "evaluations",
            "yielded",
        }:
            return "a dict of searches, next_evaluation, evaluations and yielded"
        searches = state["searches"]
        if not isinstance(searches, list) or len(searches) != count:
            return f"one entry per search ({count})"
        for entry in searches:
            if (
                not isinstance(entry, Mapping)
                or not is_count(entry.get("env_steps_used"))
                or not isinstance(entry.get("curve"), list)
            ):
                return "each search's env_steps_used (an int >= 0) and curve (a list)"
        next_evaluation = state["next_evaluation"]
        if not isinstance(next_evaluation, list) or len(next_evaluation) != count:
            return f"next_evaluation: one int per search ({count})"
        if not all(is_count(value) for value in next_evaluation):
            return "next_evaluation: ints >= 0"
        for point in state["evaluations"]:
            if (
                not isinstance(point, Mapping)
                or not isinstance(point.get("search"), int)
                or not 0 <= point["search"] < count
                or not is_count(point.get("generation"))
                or not isinstance(point.get("center"), torch.Tensor)
                or point["center"].shape != self.searches[point["search"]].pgpe.center.shape
            ):
                return "evaluations: each a search index, generation and center of its dim"
        for item in state["yielded"]:
            if (
                not isinstance(item, list)
                or len(item) != 3
                or not isinstance(item[0], int)
                or not 0 <= item[0] < count
                or not is_count(item[1])
            ):
                return "yielded: [search, generation, population mean] lists"
        return None

    def load_state_dict(self, state_dict: Mapping) -> None:
        """Restore :meth:`state_dict`: the next collection resumes where it was taken.

        Raises:
            ValueError: if ``state_dict`` is not a state of this collector's searches.
        """
        problem = self.state_problem(state_dict)
        if problem is not None:
            raise ValueError(f"not a SearchCollector state of these searches: expected {problem}.")
        for search, entry in zip(self.searches, state_dict["searches"], strict=True):
            search.env_steps_used = int(entry["env_steps_used"])
            search.curve = [dict(point) for point in entry["curve"]]
        self._resumed = {
            "next_evaluation": list(state_dict["next_evaluation"]),
            "evaluations": [dict(point) for point in state_dict["evaluations"]],
            "yielded": [list(item) for item in state_dict["yielded"]],
        }

    def shutdown(
        self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True
    ) -> None:
        """Close the env if a collection is under way."""
        if self._env is not None:
            self._env.close()
            self._env = None
