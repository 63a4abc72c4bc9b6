import json
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import SliceSampler, TensorDictReplayBuffer
from torchrl.envs.utils import step_mdp

from torchrl_opc.collectors import (
    GenerationCollector,
    PolicyPopulationCollector,
    rollout_population,
    trajectory_seed,
)
from torchrl_opc.data import MASK_KEY, TRAJECTORY_KEY, TrajectoryStore
from torchrl_opc.envs import TASKS, make_env
from torchrl_opc.modules import (
    LatentDecoderActor,
    PolicyAutoencoder,
    PolicyPopulation,
    PolicySpec,
)


def population(env_name, num_policies, seed=0):
    spec = PolicySpec.for_env(env_name)
    return PolicyPopulation.uniform(
        spec, num_policies, generator=torch.Generator().manual_seed(seed)
    )


def collect(env_name, pop, path, **kwargs):
    kwargs.setdefault("progress", False)
    return PolicyPopulationCollector(env_name, pop, storage_dir=path, **kwargs).collect()


@pytest.mark.parametrize("env_name", ["mountain_car", "reacher", "hopper"])
def test_layout_ids_and_masks(env_name, tmp_path):
    pop = population(env_name, 5)
    store = collect(env_name, pop, tmp_path, trajectories_per_policy=3, policies_per_chunk=2)
    data = store.trajectories()
    max_steps = type(make_env(env_name)).MAX_STEPS
    assert data.batch_size == (5, 3, max_steps)
    assert (data["policy_id"] == torch.arange(5).view(5, 1, 1)).all()
    assert (data["trajectory_id"] == torch.arange(3).view(1, 3, 1)).all()
    mask = data[MASK_KEY]
    length = mask.sum(-1)
    assert (length >= 1).all()
    # valid steps form a prefix, and the last valid step is the (only) done one
    assert torch.equal(mask, torch.arange(max_steps) < length.unsqueeze(-1))
    done = data["next", "done"].squeeze(-1)
    assert torch.equal(done & mask, torch.arange(max_steps) == (length - 1).unsqueeze(-1))
    assert (data["observation"][~mask] == 0).all()
    # distinct initial states for the trajectories of one policy
    first = data["observation"][:, :, 0]
    assert (first[:, 0] != first[:, 1]).any(-1).all()


@pytest.mark.parametrize("env_name", ["mountain_car", "reacher", "hopper"])
def test_stored_actions_are_each_policys_mean_action(env_name, tmp_path):
    pop = population(env_name, 4)
    data = collect(env_name, pop, tmp_path, trajectories_per_policy=2).trajectories()
    for i in range(4):
        mask = data[MASK_KEY][i]
        mean, _ = pop.to_module(i)(data["observation"][i][mask])
        # float32 sums of 32 terms of size ~100 (weights in +-2.5) in another order
        torch.testing.assert_close(data["action"][i][mask], mean, atol=1e-4, rtol=1e-4)
    # transitions chain: next observation of step t is the observation of step t + 1
    both = data[MASK_KEY][..., 1:]
    torch.testing.assert_close(
        data["next", "observation"][..., :-1, :][both], data["observation"][..., 1:, :][both]
    )


def test_same_seed_bit_identical_other_seed_differs(tmp_path):
    pop = population("hopper", 6)
    a = collect("hopper", pop, tmp_path / "a", trajectories_per_policy=2, seed=3).trajectories()
    b = collect("hopper", pop, tmp_path / "b", trajectories_per_policy=2, seed=3).trajectories()
    c = collect("hopper", pop, tmp_path / "c", trajectories_per_policy=2, seed=4).trajectories()
    assert (a == b).all()
    assert not torch.equal(a["observation"][:, :, 0], c["observation"][:, :, 0])


def test_store_reloads_exactly(tmp_path):
    pop = population("reacher", 3)
    store = collect("reacher", pop, tmp_path, trajectories_per_policy=2)
    loaded = TrajectoryStore.load(tmp_path)
    assert loaded.complete and loaded.meta == store.meta
    assert (loaded.trajectories() == store.trajectories()).all()
    assert loaded.buffer.sample(4).batch_size == (4,)  # one item per step


def test_store_holds_valid_steps_only_and_slices_follow_trajectories(tmp_path):
    pop = population("hopper", 6)
    store = collect("hopper", pop, tmp_path, trajectories_per_policy=2)
    padded = store.trajectories()
    assert "mask" not in padded.keys()  # TorchRL's ("collector", "mask") only
    assert store.num_steps == int(padded[MASK_KEY].sum()) == len(store.buffer)
    assert torch.equal(store.trajectory_lengths(), padded[MASK_KEY].sum(-1))
    files = sum(f.stat().st_size for f in (tmp_path / "storage").rglob("*.memmap"))
    assert files == store.nbytes
    per_step = sum(v[0].numel() * v.element_size() for v in store.steps().values(True, True))
    assert store.nbytes == store.num_steps * per_step
    sampler = SliceSampler(slice_len=4, traj_key=TRAJECTORY_KEY, strict_length=False)
    buffer = TensorDictReplayBuffer(storage=store.buffer.storage, sampler=sampler, batch_size=40)
    sample = buffer.sample()
    ids = sample[TRAJECTORY_KEY]
    starts = torch.cat([torch.tensor([True]), ids[1:] != ids[:-1]])
    for slice_ids in torch.tensor_split(ids, starts.nonzero().squeeze(-1)[1:].tolist()):
        assert (slice_ids == slice_ids[0]).all()  # a slice never crosses two trajectories


def rolled_out_alone(env_name, pop, p, j, seed):
    """Trajectory ``j`` of policy ``p`` of a collection of ``seed``, rolled out by itself."""
    env = make_env(env_name)
    td = env.reset(seeds=[trajectory_seed(seed, p, j)])
    observations, actions = [], []
    while True:
        td = pop[p](td)
        observations.append(td["observation"][0])
        actions.append(td["action"][0])
        td = env.step(td)
        if td["next", "done"].all():
            return torch.stack(observations), torch.stack(actions)
        td = step_mdp(td)


def assert_store_equals_alone(store, alone):
    data = store.trajectories()
    for (p, j), (observations, actions) in alone.items():
        length = int(data[MASK_KEY][p, j].sum())
        assert length == len(observations)
        assert torch.equal(data["observation"][p, j, :length], observations), (p, j)
        assert torch.equal(data["action"][p, j, :length], actions), (p, j)


@pytest.mark.parametrize("env_name", ["mountain_car", "reacher", "hopper"])
def test_continuous_batching_equals_each_trajectory_rolled_out_alone(env_name, tmp_path):
    pop = population(env_name, 5, seed=2)
    n, seed = 2, 7
    # Few slots: most trajectories start in a slot another one has just left.
    store = collect(env_name, pop, tmp_path, trajectories_per_policy=n, num_slots=3, seed=seed)
    alone = {
        (p, j): rolled_out_alone(env_name, pop, p, j, seed) for p in range(5) for j in range(n)
    }
    assert_store_equals_alone(store, alone)


@pytest.mark.parametrize("num_threads", [1, 2])
@pytest.mark.parametrize("scale", [2.5, 0.1])
def test_hopper_trajectories_equal_alone_whatever_the_slots_and_threads(
    scale, num_threads, tmp_path
):
    # The paper's weights (hoppers fall within ~10 steps, saturated heads) and small ones
    # (episodes of 20-160 steps, every layer in its sensitive range); the trajectories rolled
    # out alone on 1 or 2 torch threads, the stores with 1, 3 and 48 slots.
    spec = PolicySpec.for_env("hopper")
    gen = torch.Generator().manual_seed(2)
    pop = PolicyPopulation.uniform(spec, 6, -scale, scale, generator=gen)
    previous = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        alone = {
            (p, j): rolled_out_alone("hopper", pop, p, j, 5) for p in range(6) for j in range(2)
        }
    finally:
        torch.set_num_threads(previous)
    assert max(len(o) for o, _ in alone.values()) > (10 if scale == 2.5 else 100)
    for num_slots in (1, 3, 48):
        path = tmp_path / str(num_slots)
        store = collect("hopper", pop, path, trajectories_per_policy=2, num_slots=num_slots, seed=5)
        assert_store_equals_alone(store, alone)


def test_trajectories_do_not_depend_on_chunks_or_slots(tmp_path):
    pop = population("hopper", 9, seed=1)
    reference = collect("hopper", pop, tmp_path / "ref", trajectories_per_policy=2).steps()
    for chunk, slots in [(4, 5), (1, 1), (2, 3)]:
        other = collect(
            "hopper",
            pop,
            tmp_path / f"{chunk}_{slots}",
            trajectories_per_policy=2,
            policies_per_chunk=chunk,
            num_slots=slots,
        ).steps()
        assert (other == reference).all()


def test_interrupted_collection_resumes_without_duplicates_or_gaps(tmp_path, monkeypatch):
    pop = population("mountain_car", 10)
    kwargs = dict(trajectories_per_policy=2, policies_per_chunk=3, seed=1, progress=False)
    reference = collect("mountain_car", pop, tmp_path / "ref", **kwargs).trajectories()

    original = TrajectoryStore.write_chunk

    def die_while_writing_third_chunk(self, chunk, steps):
        if chunk < 2:
            return original(self, chunk, steps)
        for _, file, _, _, row in self._entries():
            with open(file, "ab") as handle:
                handle.write(b"\x01" * row * 3)  # bytes past the committed steps, uncommitted
        raise KeyboardInterrupt("simulated interruption")

    monkeypatch.setattr(TrajectoryStore, "write_chunk", die_while_writing_third_chunk)
    with pytest.raises(KeyboardInterrupt):
        collect("mountain_car", pop, tmp_path / "run", **kwargs)
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    assert len(meta["chunks"]) == 2
    interrupted = TrajectoryStore.load(tmp_path / "run", verify=True)  # the tail is ignored
    assert len(interrupted) == 12 and not interrupted.complete
    monkeypatch.setattr(TrajectoryStore, "write_chunk", original)

    resumed = PolicyPopulationCollector("mountain_car", pop, storage_dir=tmp_path / "run", **kwargs)
    chunks = [(chunk[TRAJECTORY_KEY] // 2).unique().tolist() for chunk in resumed]
    assert chunks == [[6, 7, 8], [9]]  # only the chunks that were missing
    assert (resumed.store.trajectories() == reference).all()
    TrajectoryStore.load(tmp_path / "run", verify=True)
    assert (
        list(PolicyPopulationCollector("mountain_car", pop, storage_dir=tmp_path / "run", **kwargs))
        == []
    )


def test_resuming_with_other_arguments_is_refused(tmp_path):
    pop = population("mountain_car", 4)
    collect("mountain_car", pop, tmp_path, seed=0)
    with pytest.raises(ValueError, match="seed"):
        collect("mountain_car", pop, tmp_path, seed=1)
    with pytest.raises(ValueError, match="population_sha1"):
        collect("mountain_car", population("mountain_car", 4, seed=9), tmp_path, seed=0)


def test_downsampling_keeps_every_kth_step(tmp_path):
    pop = population("reacher", 3)
    full = collect("reacher", pop, tmp_path / "full").trajectories()
    down = collect("reacher", pop, tmp_path / "down", downsample=4).trajectories()
    assert down.shape[-1] == math.ceil(50 / 4)
    torch.testing.assert_close(down["observation"], full["observation"][..., ::4, :])
    assert torch.equal(down[MASK_KEY], full[MASK_KEY][..., ::4])


@pytest.mark.parametrize("env_name", ["mountain_car", "reacher", "hopper"])
def test_rewards_recomputed_from_reward_free_store_equal_env_rewards(env_name, tmp_path):
    pop = population(env_name, 8)
    free = collect(env_name, pop, tmp_path / "free", trajectories_per_policy=2)
    for task in TASKS[env_name]:
        paid = collect(env_name, pop, tmp_path / task, task=task, trajectories_per_policy=2)
        data = paid.trajectories()
        reward = data["next", "reward"].squeeze(-1).to(torch.float64)
        expected = (reward * data[MASK_KEY]).sum(-1).to(torch.float32)
        torch.testing.assert_close(free.episode_returns(task), expected)


def test_bad_arguments_raise(tmp_path):
    pop = population("mountain_car", 2)
    with pytest.raises(ValueError, match="mountain_car"):
        PolicyPopulationCollector("cartpole", pop)
    with pytest.raises(ValueError, match="trajectories_per_policy"):
        PolicyPopulationCollector("mountain_car", pop, trajectories_per_policy=0)
    with pytest.raises(TypeError, match="PolicyPopulation"):
        PolicyPopulationCollector("mountain_car", pop.params)
    with pytest.raises(ValueError, match="not a trajectory store"):
        TrajectoryStore.load(tmp_path)


class OwnActor(TensorDictModuleBase):
    """A user's own actor: reads the observation and the slot's policy id, writes the action."""

    in_keys = ["observation", "policy_id"]
    out_keys = ["action"]

    def __init__(self, population):
        super().__init__()
        self.params = population.params  # no PolicyPopulation inside: only the ids select
        self.spec = population.policy_spec

    def forward(self, td):
        policies = PolicyPopulation(self.spec, self.params[td["policy_id"]])
        # rowwise: the product the population acts with (bit-identical whatever the batch)
        action = policies.mean_action(td["observation"].unsqueeze(1), rowwise=True).squeeze(1)
        return td.set("action", action)


def test_a_users_own_actor_runs_in_the_population_collector(tmp_path):
    pop = population("hopper", 7, seed=3)
    kwargs = dict(trajectories_per_policy=2, policies_per_chunk=3, num_slots=4, seed=2)
    reference = collect("hopper", pop, tmp_path / "population", **kwargs).steps()
    own = collect("hopper", OwnActor(pop), tmp_path / "own", num_policies=7, **kwargs)
    assert (own.steps() == reference).all()  # the same policies, called as a module
    with pytest.raises(ValueError, match="num_policies is needed"):
        PolicyPopulationCollector("hopper", OwnActor(pop))
    with pytest.raises(ValueError, match="num_policies=5, but the policy holds 7"):
        PolicyPopulationCollector("hopper", pop, num_policies=5)


def test_generation_collector_calls_the_actor_stochastic_included():
    spec = PolicySpec.for_env("reacher")
    ae = PolicyAutoencoder(spec.num_params, 2)
    gen = torch.Generator().manual_seed(0)
    actors = {
        det: LatentDecoderActor(ae, spec, torch.zeros(3, 2), deterministic=det, generator=gen)
        for det in (True, False)
    }
    batches = {}
    for det, actor in actors.items():
        env = make_env("reacher", "speed", num_envs=6, seed=1)
        batches[det] = next(iter(GenerationCollector(env, actor, max_steps=50, generations=1)))
    pop = actors[True].population
    for det, batch in batches.items():
        mean = pop.mean_action(batch["observation"][:, 0].view(3, 2, -1)).reshape(6, -1)
        close = torch.allclose(batch["action"][:, 0], mean, atol=1e-5)
        assert close == det  # the mean, or the sampled actions: the actor is called
    collector = GenerationCollector(
        make_env("reacher", "speed", num_envs=6, seed=1), actors[True], max_steps=50, generations=2
    )
    batches_seen = list(collector)
    stats = collector.stats()  # TorchRL's snapshot: the valid steps delivered, the batches
    assert stats["frames"] == sum(int(b[MASK_KEY].sum()) for b in batches_seen) > 0
    assert stats["batches"] == 2
    own = next(
        iter(
            GenerationCollector(
                make_env("reacher", "speed", num_envs=6, seed=1),
                OwnActor(pop),
                max_steps=50,
                generations=1,
                num_policies=3,
            )
        )
    )
    assert (own == batches[True]).all()


def test_the_step_loops_run_on_one_torch_thread_and_restore_the_callers(tmp_path, monkeypatch):
    seen = []
    original = PolicyPopulation.forward

    def spy(self, td):
        seen.append(torch.get_num_threads())
        return original(self, td)

    monkeypatch.setattr(PolicyPopulation, "forward", spy)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        collect("reacher", population("reacher", 2), tmp_path)
        rollout_population(make_env("reacher", num_envs=2), population("reacher", 2), 50)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert seen and set(seen) == {1}


def _generation_collector(policy, generations: int = 2, seed: int = 1) -> GenerationCollector:
    env = make_env("reacher", "speed", num_envs=4, seed=seed)
    return GenerationCollector(env, policy, max_steps=50, generations=generations)


def test_generation_collector_keeps_torchrls_collector_contract():
    spec = PolicySpec.for_env("reacher")
    pop = PolicyPopulation.uniform(spec, 4, generator=torch.Generator().manual_seed(0))
    collector = _generation_collector(pop)
    assert collector.frames_per_batch == 4 * 50 and collector.total_frames == -1
    batches = list(collector)
    stats = collector.stats()  # TorchRL's counters: every step delivered, every episode ended
    frames = sum(int(b[MASK_KEY].sum()) for b in batches)
    assert stats["stepped_frames"] == stats["trajectory_completed_frames"] == frames > 0
    assert stats["completed_trajectories"] == 8 and stats["trajectory_pending_frames"] == 0
    # weights: none (the policy acts here), a module or a TensorDict of the same structure
    collector.update_policy_weights_()
    other = PolicyPopulation.uniform(spec, 4, generator=torch.Generator().manual_seed(1))
    collector.update_policy_weights_(other)
    assert torch.equal(pop.params, other.params)
    collector.update_policy_weights_(TensorDict.from_module(other).apply(torch.zeros_like))
    assert not pop.params.any()
    with pytest.raises(ValueError, match="entries and shapes"):
        collector.update_policy_weights_(TensorDict(params=torch.zeros(2, 3)))
    # shutdown closes the env, as TorchRL's collectors do
    collector.shutdown()
    assert collector.env.is_closed


def test_generation_collector_static_seed_repeats_the_initial_states():
    spec = PolicySpec.for_env("reacher")
    pop = PolicyPopulation.uniform(spec, 4, generator=torch.Generator().manual_seed(0))
    static, moving = _generation_collector(pop, seed=0), _generation_collector(pop, seed=0)
    static.set_seed(7, static_seed=True)
    moving.set_seed(7)
    first, second = (b["observation"][:, 0] for b in static)
    assert torch.equal(first, second)  # every generation from the same initial states
    first, second = (b["observation"][:, 0] for b in moving)
    assert not torch.equal(first, second)


def test_trajectory_collectors_refuse_a_static_seed_and_count_their_batches(tmp_path):
    spec = PolicySpec.for_env("mountain_car")
    pop = PolicyPopulation.uniform(spec, 3, generator=torch.Generator().manual_seed(0))
    collector = PolicyPopulationCollector(
        "mountain_car", pop, trajectories_per_policy=2, storage_dir=tmp_path / "s", progress=False
    )
    with pytest.raises(ValueError, match="static_seed"):
        collector.set_seed(0, static_seed=True)
    store = collector.collect()
    stats = collector.stats()
    assert stats["stepped_frames"] == stats["frames"] == store.num_steps
    assert stats["completed_trajectories"] == 6 and stats["trajectory_pending_frames"] == 0
    collector.update_policy_weights_()  # the population acts in this process


def test_len_reads_the_store_and_writes_nothing(tmp_path):
    """``len(collector)`` made the store's lock and meta.json: asking writes nothing now."""
    pop = population("mountain_car", 5)
    kwargs = dict(trajectories_per_policy=1, policies_per_chunk=2, progress=False)
    path = tmp_path / "store"
    collector = PolicyPopulationCollector("mountain_car", pop, storage_dir=path, **kwargs)
    assert len(collector) == 3  # 5 policies in chunks of 2
    assert not path.exists() or list(path.iterdir()) == []
    collector.collect()
    assert len(PolicyPopulationCollector("mountain_car", pop, storage_dir=path, **kwargs)) == 0


def test_rollouts_call_the_policy_by_its_own_keys():
    """The rollouts read a policy's ``out_keys`` (they read ``"action"`` whatever it wrote)."""
    pop = population("mountain_car", 2)
    renamed = PolicyPopulation(pop.policy_spec, pop.params, out_keys=["my_action"])
    plain = rollout_population(make_env("mountain_car", num_envs=4, seed=0), pop, 30)
    again = rollout_population(make_env("mountain_car", num_envs=4, seed=0), renamed, 30)
    assert torch.equal(plain["action"], again["action"])
    assert torch.equal(plain["observation"], again["observation"])
