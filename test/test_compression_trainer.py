"""Tests of Alg. 1: coverage rule, policy datasets, CompressionTrainer (train, log, resume)."""

from __future__ import annotations

import math
import re

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.record.loggers import CSVLogger

from torchrl_opc._io import save_checked
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.data import MASK_KEY, DistinctPrioritizedSampler, policy_dataset
from torchrl_opc.evaluation import CompressionYardstick
from torchrl_opc.modules import PolicyAutoencoder, PolicyPopulation, PolicySpec
from torchrl_opc.objectives import ActionKLLoss, OccupancyKLLoss
from torchrl_opc.trainers import CompressionTrainer, coverage_iterations
from torchrl_opc.trainers.compression import CHECKPOINT_FORMAT, CHECKPOINT_VERSION


@pytest.mark.parametrize("num_policies,batch_size", [(2500, 5), (100, 5), (7, 3), (40, 39)])
def test_coverage_iterations_is_the_smallest_sufficient(num_policies, batch_size) -> None:
    n = coverage_iterations(num_policies, batch_size)
    miss = 1 - batch_size / num_policies  # a given policy is not in one uniform batch
    assert 1 - miss**n >= 0.99
    assert 1 - miss ** (n - 1) < 0.99
    # direct simulation: fraction of policies drawn after n batches of P distinct policies
    gen = torch.Generator().manual_seed(0)
    drawn = torch.zeros(200, num_policies, dtype=torch.bool)
    for _ in range(n):
        idx = torch.rand(200, num_policies, generator=gen).topk(batch_size, dim=1).indices
        drawn.scatter_(1, idx, True)
    assert drawn.float().mean() > 0.985


def test_coverage_iterations_edge_and_bad_input() -> None:
    assert coverage_iterations(5, 5) == 1
    assert coverage_iterations(10, 1, coverage=0.5) == math.ceil(math.log(0.5) / math.log(0.9))
    with pytest.raises(ValueError, match="batch_size must not exceed"):
        coverage_iterations(4, 5)
    with pytest.raises(ValueError, match="coverage"):
        coverage_iterations(10, 2, coverage=1.0)
    with pytest.raises(ValueError, match="num_policies"):
        coverage_iterations(0, 1)


@pytest.fixture(scope="module")
def reacher_data(tmp_path_factory):
    spec = PolicySpec.for_env("reacher")
    pop = PolicyPopulation.uniform(spec, 40, generator=torch.Generator().manual_seed(1))
    store = PolicyPopulationCollector(
        "reacher",
        pop,
        trajectories_per_policy=3,
        storage_dir=tmp_path_factory.mktemp("store"),
        seed=1,
        progress=False,
    ).collect()
    return spec, policy_dataset(pop.params, store)


def test_policy_dataset_layout(reacher_data) -> None:
    spec, data = reacher_data
    assert data.batch_size == torch.Size([40])
    assert data["params"].shape == (40, spec.num_params)
    assert data["observation"].shape == (40, 3, 50, spec.obs_dim)
    assert data[MASK_KEY].all()  # reacher never terminates early
    with pytest.raises(ValueError, match="params must be"):
        policy_dataset(data["params"][:5], _store_of(data))


def _store_of(data):
    class FakeStore:  # just enough of a TrajectoryStore for the shape check
        def trajectories(self, keys=None):
            return data.select(*(keys or ("observation", "action")), MASK_KEY)

    return FakeStore()


def _trainer(spec, data, loss_cls=OccupancyKLLoss, **kwargs) -> CompressionTrainer:
    torch.manual_seed(kwargs.pop("init_seed", 0))
    ae = PolicyAutoencoder.from_dataset(data["params"], latent_dim=2)
    loss = loss_cls(ae, spec, k=10) if loss_cls is OccupancyKLLoss else loss_cls(ae, spec)
    return CompressionTrainer(loss, data, **{"progress": False, **kwargs})


def _dataset(env_name: str, num_policies: int, trajectories: int, tmp_path):
    spec = PolicySpec.for_env(env_name)
    pop = PolicyPopulation.uniform(spec, num_policies, generator=torch.Generator().manual_seed(1))
    store = PolicyPopulationCollector(
        env_name,
        pop,
        trajectories_per_policy=trajectories,
        storage_dir=tmp_path / env_name,
        seed=1,
        progress=False,
    ).collect()
    return spec, policy_dataset(pop.params, store)


@pytest.mark.parametrize("env_name, stride", [("reacher", 1), ("mountain_car", 10)])
def test_short_training_beats_the_untrained_autoencoder_in_rollouts(
    env_name, stride, tmp_path
) -> None:
    """Judged by the rollout yardstick, not by the loss: trained < untrained."""
    spec, data = _dataset(env_name, 40, 3, tmp_path)
    yardstick = CompressionYardstick(env_name, data["params"], trajectories_per_policy=2)
    torch.manual_seed(0)
    autoencoder = PolicyAutoencoder.from_dataset(data["params"], latent_dim=2)
    before = yardstick(autoencoder)
    loss = OccupancyKLLoss(autoencoder, spec, k=10, particle_stride=stride)
    trainer = CompressionTrainer(
        loss, data, batch_size=5, inner_steps=5, iterations=30, lr=3e-3, progress=False
    )
    trainer.train()
    after = yardstick(autoencoder)
    assert after["kl_forward"] < 0.75 * before["kl_forward"], (before, after)


def test_action_kl_training_on_trajectory_layout(reacher_data) -> None:
    spec, data = reacher_data
    trainer = _trainer(spec, data, loss_cls=ActionKLLoss, batch_size=5, inner_steps=3, lr=3e-3)
    assert trainer.iterations == coverage_iterations(40, 5)
    history = trainer.train()
    first, last = history["loss_action_kl"][:5].mean(), history["loss_action_kl"][-5:].mean()
    assert last < 0.5 * first


def _stopped_at(trainer: CompressionTrainer, iteration: int) -> None:
    """Train ``trainer`` until a Ctrl-C right after ``iteration`` (its ``post_steps`` hooks ran)."""

    def stop():
        if trainer.iteration == iteration:
            raise KeyboardInterrupt

    trainer.register_op("post_steps", stop)
    with pytest.raises(KeyboardInterrupt):
        trainer.train()


@pytest.mark.parametrize("prioritized", [False, True])
def test_resume_after_interruption_is_exact(reacher_data, tmp_path, prioritized) -> None:
    spec, data = reacher_data

    def sampler():  # a fresh one per trainer; the checkpoint carries its priorities
        return DistinctPrioritizedSampler(len(data), alpha=1.0, beta=0.5) if prioritized else None

    kwargs = dict(batch_size=5, inner_steps=2, iterations=6, seed=3)
    straight = _trainer(spec, data, sampler=sampler(), **kwargs)
    straight.train()

    path = tmp_path / "ckpt.pt"
    crashing = _trainer(
        spec, data, checkpoint_path=path, checkpoint_interval=3, sampler=sampler(), **kwargs
    )
    _stopped_at(crashing, 4)
    assert read_checkpoint(path)["iteration"] == 3

    resumed = _trainer(spec, data, checkpoint_path=path, init_seed=99, sampler=sampler(), **kwargs)
    history = resumed.train()
    assert resumed.sampler.state_dict().keys() == straight.sampler.state_dict().keys()
    for key, value in straight.sampler.state_dict().items():
        assert torch.equal(
            torch.as_tensor(resumed.sampler.state_dict()[key]), torch.as_tensor(value)
        )
    for key, value in straight.loss_module.state_dict().items():
        torch.testing.assert_close(resumed.loss_module.state_dict()[key], value, rtol=0, atol=0)
    assert (history == torch.stack(straight.history)).all()
    assert not path.with_name(path.name + ".tmp").exists()


def test_checkpoints_by_time_lose_at_most_that_much_work(reacher_data, tmp_path) -> None:
    """A Ctrl-C at iteration 3 of 228 reran from 0 (checkpoints every 100 iterations): with
    checkpoint_seconds the last finished iteration is saved, and the resumed run is exact."""
    spec, data = reacher_data
    kwargs = dict(batch_size=5, inner_steps=2, iterations=6, seed=3)
    straight = _trainer(spec, data, **kwargs)
    straight.train()
    path = tmp_path / "ckpt.pt"
    crashing = _trainer(spec, data, checkpoint_path=path, checkpoint_seconds=0.0, **kwargs)
    _stopped_at(crashing, 4)
    assert read_checkpoint(path)["iteration"] == 4  # not 0: the interval is 100
    resumed = _trainer(spec, data, checkpoint_path=path, **kwargs)
    resumed.train()
    for key, value in straight.loss_module.state_dict().items():
        assert torch.equal(resumed.loss_module.state_dict()[key], value), key
    with pytest.raises(ValueError, match="checkpoint_seconds"):
        _trainer(spec, data, checkpoint_seconds=-1.0)


def test_progress_without_a_terminal_is_plain_lines(reacher_data, capsys) -> None:
    """With output to a file the log said nothing for 47 minutes: a plain line every 30 s (and
    at the end) names the stage, the iterations done, the time elapsed and the ETA."""
    spec, data = reacher_data
    trainer = _trainer(spec, data, batch_size=5, inner_steps=1, iterations=3, progress=True)
    trainer.train()
    err = capsys.readouterr().err  # where tqdm draws on a terminal
    assert re.search(r"^\[compression\] 3 / 3 iterations, \d+:\d\d elapsed, ETA 0:00$", err, re.M)
    assert "\r" not in err


def test_checkpoint_of_another_run_refused(reacher_data, tmp_path) -> None:
    spec, data = reacher_data
    path = tmp_path / "ckpt.pt"
    _trainer(spec, data, iterations=2, inner_steps=1, checkpoint_path=path).train()
    with pytest.raises(ValueError, match="iterations=2"):
        _trainer(spec, data, iterations=3, inner_steps=1, checkpoint_path=path).train()


def test_csv_logger_gets_the_loss(reacher_data, tmp_path) -> None:
    spec, data = reacher_data
    logger = CSVLogger(exp_name="ae", log_dir=str(tmp_path))
    _trainer(spec, data, iterations=4, inner_steps=1, log_interval=2, logger=logger).train()
    rows = (tmp_path / "ae" / "scalars" / "loss_occupancy_kl.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in rows] == ["2", "4"]


def test_diagnostics_logged_and_resumed(reacher_data, tmp_path) -> None:
    """Held-out loss at each logged point, the yardstick every N iterations, both resumed."""
    spec, data = reacher_data
    held_out = data[35:40].to_tensordict()
    yardstick = CompressionYardstick("reacher", data["params"][:6], trajectories_per_policy=1)
    logger = CSVLogger(exp_name="ae", log_dir=str(tmp_path))
    kwargs = dict(iterations=5, inner_steps=1, log_interval=2, eval_batch=held_out)
    path = tmp_path / "ckpt.pt"
    trainer = _trainer(
        spec,
        data[:35],
        logger=logger,
        yardstick=yardstick,
        yardstick_interval=3,
        checkpoint_path=path,
        **kwargs,
    )
    trainer.train()
    scalars = tmp_path / "ae" / "scalars"
    for name in ("loss_occupancy_kl", "mean_action_error", "log_std_at_bound"):
        rows = (scalars / f"eval/{name}.csv").read_text().splitlines()
        assert [row.split(",")[0] for row in rows] == ["2", "4", "5"]
    rows = (scalars / "yardstick/kl_forward.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in rows] == ["3", "5"]
    assert (scalars / "yardstick/return_error/speed.csv").is_file()
    assert [entry["iteration"] for entry in trainer.yardstick_history] == [3, 5]
    expected = trainer.evaluate(held_out)
    assert "eval_batch" not in held_out.keys() and "knn_indices" not in held_out.keys()
    resumed = _trainer(
        spec,
        data[:35],
        yardstick=yardstick,
        yardstick_interval=3,
        checkpoint_path=path,
        init_seed=7,
        **kwargs,
    )
    resumed.train()  # nothing left to do: the checkpoint is of the finished run
    assert resumed.yardstick_history == trainer.yardstick_history
    torch.testing.assert_close(resumed.evaluate(held_out), expected)
    with pytest.raises(ValueError, match="yardstick_interval"):
        _trainer(spec, data, yardstick=yardstick)


def test_bad_arguments(reacher_data) -> None:
    spec, data = reacher_data
    with pytest.raises(TypeError, match="loss_module"):
        CompressionTrainer(torch.nn.Linear(2, 2), data)
    loss = OccupancyKLLoss(PolicyAutoencoder(spec.num_params, 2), spec)
    with pytest.raises(TypeError, match="dataset"):
        CompressionTrainer(loss, data["params"])
    with pytest.raises(ValueError, match="inner_steps"):
        CompressionTrainer(loss, data, inner_steps=0)


def test_same_seed_same_weights_with_two_threads(reacher_data) -> None:
    spec, data = reacher_data
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        runs = []
        for _ in range(2):  # 3,000 states x 30 neighbors: large enough for parallel kernels
            torch.manual_seed(0)
            ae = PolicyAutoencoder.from_dataset(data["params"], latent_dim=2)
            loss = OccupancyKLLoss(ae, spec, k=30)
            trainer = CompressionTrainer(
                loss, data, batch_size=20, inner_steps=3, iterations=4, seed=1, progress=False
            )
            trainer.train()
            runs.append(trainer)
    finally:
        torch.set_num_threads(threads)
    for key, value in runs[0].loss_module.state_dict().items():
        assert torch.equal(runs[1].loss_module.state_dict()[key], value), key
    assert not torch.are_deterministic_algorithms_enabled()  # the caller's setting is back


def test_mini_batches_hold_distinct_policies(reacher_data) -> None:
    """Distinct policies in every batch, uniform over the dataset, batch_size <= D."""
    spec, data = reacher_data
    trainer = _trainer(spec, data[:8], batch_size=5, iterations=1)
    counts = torch.zeros(8)
    for _ in range(400):
        ids = trainer.replay_buffer.sample()["params"][:, 0]
        assert len(set(ids.tolist())) == 5
        counts += (data[:8]["params"][:, 0][:, None] == ids[None]).any(1).float()
    # each policy is in a batch with probability 5 / 8
    torch.testing.assert_close(counts / 400, torch.full((8,), 5 / 8), atol=0.08, rtol=0)
    with pytest.raises(ValueError, match="batch_size must not exceed"):
        _trainer(spec, data[:4], batch_size=5, iterations=3)


def test_prioritized_sampler_draws_by_priority_with_torchrls_weights() -> None:
    """Single draws follow ``(p + eps)^alpha`` (never-updated items at the largest priority);
    batches hold distinct items; the weights are ``(N P(i))^-beta`` over their largest."""
    sampler = DistinctPrioritizedSampler(6, alpha=0.5, beta=0.7)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(6),
        sampler=sampler,
        generator=torch.Generator().manual_seed(0),
    )
    rb.extend(TensorDict(x=torch.arange(6), batch_size=[6]))
    torch.testing.assert_close(sampler.probabilities(6), torch.full((6,), 1 / 6).double())
    rb.update_priority(torch.tensor([0, 1, 2, 3]), torch.tensor([1.0, 4.0, 9.0, 0.0]))
    mass = torch.tensor([1.0, 2.0, 3.0, 0.0, 3.0, 3.0]).double()  # 4, 5 counted at 9
    mass[3] = 1e-4  # (0 + eps)^0.5
    expected = mass / mass.sum()
    torch.testing.assert_close(sampler.probabilities(6), expected)
    counts = torch.zeros(6)
    for _ in range(3000):
        batch = rb.sample(1)
        counts[batch["x"]] += 1
        i = int(batch["x"])
        want = (6 * expected[i]) ** -0.7 / (6 * expected.min()) ** -0.7
        torch.testing.assert_close(batch["priority_weight"], want.reshape(1))
    torch.testing.assert_close(counts / 3000, expected.float(), atol=0.03, rtol=0)
    for _ in range(50):
        assert len(set(rb.sample(5)["x"].tolist())) == 5
    with pytest.raises(ValueError, match="priority must be finite"):
        sampler.update_priority(torch.tensor([0]), torch.tensor([-1.0]))
    with pytest.raises(ValueError, match="index must lie"):
        sampler.update_priority(torch.tensor([6]), torch.tensor([1.0]))
    for name, bad in (("alpha", -1.0), ("beta", float("nan")), ("eps", "0")):
        with pytest.raises(ValueError, match=name):
            DistinctPrioritizedSampler(6, **{"alpha": 1.0, "beta": 1.0, name: bad})
    other = DistinctPrioritizedSampler(6, alpha=1.0, beta=0.7)
    with pytest.raises(ValueError, match="alpha"):
        other.load_state_dict(sampler.state_dict())
    same = DistinctPrioritizedSampler(6, alpha=0.5, beta=0.7)
    same.load_state_dict(sampler.state_dict())
    torch.testing.assert_close(same.probabilities(6), expected)


def test_prioritized_training_updates_each_drawn_policys_priority(reacher_data) -> None:
    """After every inner step the buffer holds, for the batch's policies, the per-policy KL
    the loss wrote; the loss sees the draw's importance weights."""
    spec, data = reacher_data
    sampler = DistinctPrioritizedSampler(len(data), alpha=1.0, beta=1.0)
    trainer = _trainer(spec, data, batch_size=5, inner_steps=2, iterations=4, sampler=sampler)
    seen = []

    def check(batch):
        mini_batch = batch["policies"]
        assert mini_batch["priority_weight"].shape == (5,)
        seen.append(mini_batch)
        return batch

    trainer.register_op("batch_process", check)
    trainer.train()
    last = seen[-1]
    assert torch.equal(sampler._priorities[last["index"]], last["td_error"])
    drawn = torch.cat([batch["index"] for batch in seen]).unique()
    assert torch.equal(sampler._updated.nonzero().squeeze(-1), drawn)
    assert trainer.fingerprint()["sampler"] == {"alpha": 1.0, "beta": 1.0, "eps": 1e-8}
    assert "sampler" not in _trainer(spec, data, iterations=1).fingerprint()
    with pytest.raises(ValueError, match="max_capacity"):
        _trainer(spec, data, sampler=DistinctPrioritizedSampler(3, alpha=1.0, beta=1.0))
    with pytest.raises(ValueError, match="OccupancyKLLoss"):
        _trainer(spec, data, loss_cls=ActionKLLoss, sampler=DistinctPrioritizedSampler(40, 1, 1))
    with pytest.raises(TypeError, match="sampler"):
        _trainer(spec, data, sampler="prioritized")


def test_checkpoint_without_fingerprint_is_checked_by_shape(reacher_data, tmp_path) -> None:
    """A checkpoint of an older torchrl_opc resumes with a warning if its shapes fit."""
    spec, data = reacher_data
    path = tmp_path / "ckpt.pt"
    kwargs = dict(iterations=2, inner_steps=1)
    _trainer(spec, data, checkpoint_path=path, **kwargs).train()
    state = read_checkpoint(path)
    del state["fingerprint"]
    save_checked(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, state)
    resumed = _trainer(spec, data, checkpoint_path=path, init_seed=5, **kwargs)
    with pytest.warns(UserWarning, match="no fingerprint"):
        resumed.train()
    assert resumed.iteration == 2
    torch.manual_seed(0)
    wider = OccupancyKLLoss(
        PolicyAutoencoder.from_dataset(data["params"], latent_dim=3), spec, k=10
    )
    trainer = CompressionTrainer(wider, data, progress=False, checkpoint_path=path, **kwargs)
    with pytest.raises(ValueError, match=r"ckpt\.pt.*state_shapes") as error:
        trainer.train()
    assert "size mismatch" not in str(error.value)


def test_policy_dataset_warns_on_a_downsampled_store(tmp_path) -> None:
    spec = PolicySpec.for_env("mountain_car")
    pop = PolicyPopulation.uniform(spec, 3, generator=torch.Generator().manual_seed(0))
    store = PolicyPopulationCollector(
        "mountain_car", pop, downsample=10, storage_dir=tmp_path / "s", progress=False
    ).collect()
    with pytest.warns(UserWarning, match="particle_stride"):
        policy_dataset(pop.params, store)


def test_runs_on_torchrl_trainer_with_one_search_per_mini_batch(reacher_data, monkeypatch):
    """TorchRL's loop: I optimization steps per mini-batch, the search at batch_process."""
    from torchrl.trainers import Trainer

    from torchrl_opc.objectives import occupancy_kl

    spec, data = reacher_data
    searches = []
    search = occupancy_kl.knn_indices
    monkeypatch.setattr(occupancy_kl, "knn_indices", lambda *a: searches.append(1) or search(*a))
    trainer = _trainer(spec, data, batch_size=4, inner_steps=3, iterations=5)
    assert isinstance(trainer, Trainer) and trainer.optim_steps_per_batch == 3
    history = trainer.train()
    assert len(searches) == 5  # once per mini-batch, not once per inner step
    assert trainer.collected_frames == trainer.iteration == 5  # one frame per mini-batch
    assert trainer._optim_count == 15 and history.shape == (5,)


def read_checkpoint(path):
    return CompressionTrainer.read_checkpoint(path)


def test_a_damaged_checkpoint_is_refused_naming_the_file(reacher_data, tmp_path) -> None:
    """Checksummed: a flipped bit, an unchecked file, a counter off its history: refused."""
    spec, data = reacher_data
    path = tmp_path / "ckpt.pt"
    kwargs = dict(iterations=2, inner_steps=1)
    _trainer(spec, data, checkpoint_path=path, **kwargs).train()
    sound = path.read_bytes()
    damaged = bytearray(sound)
    damaged[len(damaged) // 2] ^= 0x01
    path.write_bytes(bytes(damaged))
    with pytest.raises(ValueError, match=r"ckpt\.pt"):
        _trainer(spec, data, checkpoint_path=path, **kwargs).train()
    path.write_bytes(sound)
    state = read_checkpoint(path)
    torch.save(state, path)  # the same state without its checksum
    with pytest.raises(ValueError, match=r"ckpt\.pt.*not a CompressionTrainer checkpoint"):
        _trainer(spec, data, checkpoint_path=path, **kwargs).train()
    state["iteration"] = 0  # a finished run's counter reset: it would train again on top
    save_checked(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, state)
    with pytest.raises(ValueError, match=r"ckpt\.pt.*iteration 0 does not match its own history"):
        _trainer(spec, data, checkpoint_path=path, **kwargs).train()


def test_clip_norm_clips_each_inner_step_as_torchrls_default_stepper(reacher_data, monkeypatch):
    """clip_norm reaches TorchRL's DefaultOptimizationStepper: the clipped run differs."""
    from torch import nn

    spec, data = reacher_data
    clipped = []
    original = nn.utils.clip_grad_norm_

    def counted(params, norm):
        clipped.append(norm)
        return original(params, norm)

    monkeypatch.setattr(nn.utils, "clip_grad_norm_", counted)
    histories = {}
    for clip_norm in (None, 1e-6):
        trainer = _trainer(
            spec, data, batch_size=3, inner_steps=2, iterations=3, clip_norm=clip_norm
        )
        histories[clip_norm] = trainer.train()["loss_occupancy_kl"]
        assert ("clip_norm" in trainer.fingerprint()) == (clip_norm is not None)
    assert clipped == [1e-6] * 6  # every inner step of the clipped run, none of the other
    assert not torch.equal(histories[None], histories[1e-6])
    with pytest.raises(ValueError, match="clip_norm must be a finite number > 0"):
        _trainer(spec, data, batch_size=3, clip_norm=-1.0)
