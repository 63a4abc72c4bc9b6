import re

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from torchrl_opc._seeding import derive_seed
from torchrl_opc.collectors import Search, SearchCollector, evaluation_seed
from torchrl_opc.envs import make_env
from torchrl_opc.modules import PolicyAutoencoder, PolicyPopulation, PolicySpec
from torchrl_opc.optim import PGPE, PGPESet
from torchrl_opc.trainers import PGPESearchTrainer
from torchrl_opc.trainers.evaluation import evaluation_returns

SPEC = PolicySpec.for_env("hopper")


def quadratic(x):
    return -((x - torch.tensor([1.0, -2.0])) ** 2).sum(-1)


def test_a_search_in_a_set_equals_it_alone_bit_for_bit():
    settings = [dict(center_lr=0.1, seed=0), dict(center_lr=0.3, seed=5, lr_decay=0.97)]
    alone = [PGPE(2, 8, **kwargs) for kwargs in settings]
    both = PGPESet([PGPE(2, 8, **kwargs) for kwargs in settings])
    single = PGPESet([PGPE(2, 8, **settings[1])])
    for _ in range(25):
        x = both.ask()
        assert x.shape == (2, 8, 2)
        assert torch.equal(x, torch.stack([search.ask() for search in alone]))
        assert torch.equal(single.ask()[0], x[1])
        both.tell(quadratic(x))
        single.tell(quadratic(x[1:]))
        for search, row in zip(alone, x, strict=True):
            search.tell(quadratic(row))
    assert torch.equal(both.center, torch.stack([s.center.detach() for s in alone]))
    assert torch.equal(both.stdev, torch.stack([s.stdev.detach() for s in alone]))
    assert torch.equal(single.center[0], alone[1].center.detach())
    with pytest.raises(ValueError, match="share dim and popsize"):
        PGPESet([PGPE(2, 8), PGPE(3, 8)])
    with pytest.raises(ValueError, match=r"fitness must have shape \[2, 8\]"):
        both.tell(torch.zeros(8))


def decoders():
    torch.manual_seed(0)  # the autoencoders' initialization only
    return {
        2: PolicyAutoencoder(SPEC.num_params, 2).decode,
        3: PolicyAutoencoder(SPEC.num_params, 3).decode,
    }


def make_searches(kinds, decoder_of):
    """Searches of other dims, tasks, learning rates and budgets; ``None``: P-PGPE."""
    searches = []
    for dim, task, seed in kinds:
        if dim is None:
            init = PolicyPopulation.uniform(SPEC, 1, generator=torch.Generator().manual_seed(seed))
            pgpe = PGPE(SPEC.num_params, 4, center_init=init.params[0], stdev_init=0.1, seed=seed)
            searches.append(Search(pgpe, task, env_steps=300, seed=seed))
        else:
            pgpe = PGPE(dim, 8, center_lr=0.05 * dim, stdev_lr=0.1, seed=seed)
            decoder = decoder_of[dim]
            searches.append(Search(pgpe, task, env_steps=200 * dim, decoder=decoder, seed=seed))
    return searches


def run(searches, **kwargs):
    """Every generation's fitnesses of each search, telling each as it ends."""
    collector = SearchCollector(
        "hopper", searches, evaluation_episodes=2, evaluation_interval=150, **kwargs
    )
    fitness = [[] for _ in searches]
    for batch in collector:
        for k, index in enumerate(batch["search"].tolist()):
            fitness[index].append(batch["fitness"][k].clone())
            searches[index].pgpe.tell(batch["fitness"][k])
    return fitness


def test_searches_sharing_an_env_equal_each_alone_bit_for_bit():
    decoder_of = decoders()
    kinds = [(2, "forward", 0), (3, "backward", 1), (None, "forward", 2), (2, "standstill", 3)]
    together = make_searches(kinds, decoder_of)
    fitness_together = run(together, num_slots=7)  # fewer slots than episodes: a queue
    for index, kind in enumerate(kinds):
        alone = make_searches([kind], decoder_of)
        fitness_alone = run(alone, num_slots=3)
        assert len(fitness_alone[0]) == len(fitness_together[index]) >= 2
        for a, b in zip(fitness_alone[0], fitness_together[index], strict=True):
            assert torch.equal(a, b)
        assert torch.equal(alone[0].pgpe.center, together[index].pgpe.center)
        assert alone[0].env_steps_used == together[index].env_steps_used
        assert alone[0].curve == together[index].curve
    for search in together:
        assert search.done
        assert search.curve[0]["env_steps"] == 0
        assert search.curve[0]["population_return_mean"] is None
        assert search.curve[-1]["env_steps"] == search.env_steps_used
        steps = [point["env_steps"] for point in search.curve]
        assert steps == sorted(steps) and len(steps) >= 3


def rolled_out(task, params, seed):
    """Return and length of one episode of a policy in the env with the task's own reward."""
    env = make_env("hopper", task)
    policy = PolicyPopulation(SPEC, params[None])
    td = env.reset(seeds=[seed])
    total, length = 0.0, 0
    while True:
        td = env.step(policy(td))
        total += float(td["next", "reward"].double().sum())
        length += 1
        if td["next", "done"].all():
            return total, length
        td = step_mdp(td)


def test_fitnesses_are_the_tasks_returns_of_seeded_episodes():
    decoder_of = decoders()
    search = make_searches([(2, "backward", 4)], decoder_of)[0]
    search.episodes_per_solution = 2
    codes = search.pgpe.ask()
    params = decoder_of[2](codes).detach()
    collector = SearchCollector("hopper", [search])
    batch = next(iter(collector))
    for member in range(8):
        for episode in range(2):
            row = member * 2 + episode
            expected = rolled_out("backward", params[member], derive_seed(4, 0, 0, row))
            assert batch["returns"][0, member, episode].item() == pytest.approx(expected[0])
            assert batch["lengths"][0, member, episode].item() == expected[1]
    assert torch.equal(batch["fitness"][0], batch["returns"][0].mean(-1).float())
    assert batch["env_steps"][0] == batch["lengths"].sum()


def test_every_search_is_evaluated_on_the_same_seeded_episodes():
    decoder_of = decoders()
    # two searches of one center and decoder, other tasks' training: the same first evaluation
    searches = [
        Search(PGPE(2, 8, seed=s), task, env_steps=100, decoder=decoder_of[2], seed=s)
        for s, task in [(0, "forward"), (1, "forward")]
    ]
    run(searches)
    assert searches[0].curve[0] == searches[1].curve[0]
    center = decoder_of[2](torch.zeros(1, 2)).detach()[0]
    expected = [rolled_out("forward", center, evaluation_seed(0, e))[0] for e in range(2)]
    assert searches[0].curve[0]["return_mean"] == pytest.approx(sum(expected) / 2)
    # the baselines' measurement (SeededEvaluationHook) gives the same on the same policy
    env = make_env("hopper", "forward", num_envs=2)
    shared = evaluation_returns(env, PolicyPopulation(SPEC, center[None]), 0).mean().item()
    assert shared == pytest.approx(searches[0].curve[0]["return_mean"])


def test_an_evaluation_episode_ends_at_its_slot_s_first_done():
    from torchrl_opc.trainers.evaluation import _own_episode

    done = torch.tensor([[1, 1, 1], [0, 0, 0], [0, 0, 1], [0, 1, 0]], dtype=torch.bool)
    # done at the first step (then repeated), never done, done at the last step, done once
    expected = [[1, 0, 0], [1, 1, 1], [1, 1, 1], [1, 1, 0]]
    assert _own_episode(done).tolist() == [[bool(v) for v in row] for row in expected]


def test_evaluation_returns_count_each_slot_s_own_episode_only():
    # the rollout repeats an ended slot's last transition until every slot has ended: with
    # the standard reward (nonzero at every step) a slot that falls early must not be paid again
    params = PolicyPopulation.uniform(SPEC, 1, generator=torch.Generator().manual_seed(6)).params[0]
    env = make_env("hopper", "standard", num_envs=4)
    returns = evaluation_returns(env, PolicyPopulation(SPEC, params[None]), 0)
    alone = [rolled_out("standard", params, evaluation_seed(0, e)) for e in range(4)]
    assert len({length for _, length in alone}) > 1  # the episodes end at different steps
    assert returns.tolist() == pytest.approx([total for total, _ in alone])


def test_a_generation_must_be_told_before_the_next_batch():
    search = make_searches([(2, "forward", 0)], decoders())[0]
    iterator = iter(SearchCollector("hopper", [search]))
    next(iterator)
    with pytest.raises(RuntimeError, match="was not told the fitnesses of its generation 0"):
        next(iterator)


def test_bad_searches_are_refused():
    with pytest.raises(ValueError, match="task"):
        SearchCollector("hopper", [Search(PGPE(2, 8), "sideways", env_steps=10)])
    with pytest.raises(TypeError, match="sequence of Search"):
        SearchCollector("hopper", Search(PGPE(2, 8), "forward", env_steps=10))
    with pytest.raises(ValueError, match="env_steps"):
        Search(PGPE(2, 8), "forward", env_steps=0)
    wrong = Search(PGPE(2, 8), "forward", env_steps=10, decoder=lambda z: z)
    with pytest.raises(ValueError, match=r"decoder must give \[8, 1638\]"):
        next(iter(SearchCollector("hopper", [wrong])))


def trainer_searches(decoder_of):
    kinds = [(2, "forward", 0), (3, "backward", 1), (2, "standstill", 2)]
    return make_searches(kinds, decoder_of)


def test_the_trainer_runs_the_searches_as_the_plain_loop_does(capsys):
    decoder_of = decoders()
    plain = trainer_searches(decoder_of)
    run(plain, num_slots=9)
    searches = trainer_searches(decoder_of)
    trainer = PGPESearchTrainer(
        "hopper",
        searches,
        num_slots=9,
        evaluation_episodes=2,
        evaluation_interval=150,
    )
    capsys.readouterr()
    trainer.train()
    total = sum(search.env_steps for search in searches)  # stderr is no terminal: plain lines
    assert re.search(
        rf"^\[searches\] {total:,} / {total:,} env steps, ", capsys.readouterr().err, re.M
    )
    for a, b in zip(plain, searches, strict=True):
        assert torch.equal(a.pgpe.center, b.pgpe.center)
        assert a.curve == b.curve and a.env_steps_used == b.env_steps_used
    assert trainer.collected_frames == sum(s.env_steps_used for s in searches)
    stats = trainer.collector.stats()  # TorchRL's collector snapshot agrees
    assert stats["frames"] == trainer.collected_frames and stats["batches"] >= len(searches)


@pytest.mark.parametrize("kill_at_batch", [2, 5, 9])
def test_a_killed_search_trainer_resumes_exactly(kill_at_batch, tmp_path):
    decoder_of = decoders()
    kwargs = dict(num_slots=5, evaluation_episodes=2, evaluation_interval=150, progress_bar=False)
    straight = trainer_searches(decoder_of)
    straight_trainer = PGPESearchTrainer("hopper", straight, **kwargs)
    straight_trainer.train()

    path = tmp_path / "searches.pt"
    crashing = PGPESearchTrainer(
        "hopper", trainer_searches(decoder_of), save_trainer_file=path, **kwargs
    )
    batches = []

    def crash(batch):
        batches.append(batch)
        if len(batches) == kill_at_batch:
            raise KeyboardInterrupt

    crashing.register_op("post_steps_log", crash)  # after the batch's update, before its save
    with pytest.raises(KeyboardInterrupt):
        crashing.train()

    resumed_searches = trainer_searches(decoder_of)
    resumed = PGPESearchTrainer("hopper", resumed_searches, save_trainer_file=path, **kwargs)
    resumed.load_from_file(path)
    # the state of the last save: the batch before the kill
    told = sum(s.pgpe.generation for s in resumed_searches)
    assert told == sum(len(b) for b in batches[:-1]) > 0
    assert resumed.collected_frames == sum(int(b["lengths"].sum()) for b in batches[:-1])
    resumed.train()
    for a, b in zip(straight, resumed_searches, strict=True):
        assert torch.equal(a.pgpe.center, b.pgpe.center)
        assert torch.equal(a.pgpe.stdev, b.pgpe.stdev)
        assert a.curve == b.curve and a.env_steps_used == b.env_steps_used
    assert resumed.collected_frames == straight_trainer.collected_frames


def test_a_damaged_search_checkpoint_is_refused(tmp_path):
    decoder_of = decoders()
    path = tmp_path / "searches.pt"
    trainer = PGPESearchTrainer(
        "hopper", trainer_searches(decoder_of), save_trainer_file=path, progress_bar=False
    )
    trainer.train()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    fresh = PGPESearchTrainer("hopper", trainer_searches(decoder_of), progress_bar=False)
    with pytest.raises(ValueError, match="searches.pt"):
        fresh.load_from_file(path)
    other = tmp_path / "weights.pt"
    torch.save({"w": torch.zeros(2)}, other)
    with pytest.raises(ValueError, match="not a PGPESearchTrainer checkpoint"):
        PGPESearchTrainer("hopper", trainer_searches(decoder_of), save_trainer_file=other)


def test_search_collector_refuses_a_static_seed_and_weights():
    decoder = PolicyAutoencoder(PolicySpec.for_env("reacher").num_params, 2).decode
    collector = SearchCollector("reacher", [Search(PGPE(2, 4), "speed", 100, decoder=decoder)])
    assert collector.set_seed(3) == 3
    with pytest.raises(ValueError, match="static_seed"):
        collector.set_seed(3, static_seed=True)
    collector.update_policy_weights_()  # nothing to sync
    with pytest.raises(TypeError, match="no policy weights"):
        collector.update_policy_weights_(TensorDict(x=torch.zeros(1)))


def test_searches_of_other_popsizes_and_episodes_share_a_batch():
    """Generations of other popsizes (and episodes per solution) ending together failed in
    the batch's stack: they come as a lazy stack, and each search trained in the set equals
    itself alone, bit for bit, through the trainer."""
    decoder = PolicyAutoencoder(PolicySpec.for_env("reacher").num_params, 2).decode

    def searches():  # reacher's episodes all last 50 steps: the generations end together
        return [
            Search(PGPE(2, 4, seed=0), "speed", env_steps=800, decoder=decoder, seed=0),
            Search(
                PGPE(2, 8, seed=1),
                "radial",
                env_steps=1600,
                decoder=decoder,
                seed=1,
                episodes_per_solution=2,
            ),
        ]

    batch = next(iter(SearchCollector("reacher", searches())))
    assert batch.batch_size == (2,)
    assert [row["fitness"].shape for row in batch.unbind(0)] == [(4,), (8,)]
    assert batch[1]["returns"].shape == (8, 2)
    together = searches()
    PGPESearchTrainer("reacher", together, progress_bar=False).train()
    for index, search in enumerate(together):
        alone = searches()[index : index + 1]
        PGPESearchTrainer("reacher", alone, progress_bar=False).train()
        assert torch.equal(alone[0].pgpe.center, search.pgpe.center)
        assert alone[0].env_steps_used == search.env_steps_used
        assert alone[0].curve == search.curve
