"""Smoke tests of the SAC / TD3 / DDPG baselines built from TorchRL's trainers and losses."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.record.loggers import CSVLogger

from torchrl_opc.baselines import (
    ALGORITHMS,
    SeedGSDENoise,
    SeedLinear,
    SeedReplayBuffer,
    make_baseline_trainer,
    stacked_over_seeds,
)
from torchrl_opc.modules import PolicySpec


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("env_name,task", [("mountain_car", "standard"), ("reacher", "speed")])
def test_baseline_trains_and_evaluates(algorithm, env_name, task, tmp_path) -> None:
    logger = CSVLogger(exp_name="run", log_dir=str(tmp_path))
    trainer = make_baseline_trainer(
        algorithm,
        env_name,
        task,
        total_frames=96,
        frames_per_batch=32,
        optim_steps_per_batch=4,
        init_random_frames=32,
        batch_size=16,
        critic_cells=32,
        eval_interval=1,
        logger=logger,
        progress_bar=False,
    )
    actor_before = [
        p.detach().clone() for p in trainer.loss_module.actor_network_params.values(True, True)
    ]
    trainer.train()
    actor_after = list(trainer.loss_module.actor_network_params.values(True, True))
    assert trainer.collected_frames == 96
    assert any(not torch.equal(a, b) for a, b in zip(actor_before, actor_after, strict=True))
    evaluations = logger.experiment.scalars["evaluation_return_mean"]  # (env steps, return)
    assert [step for step, _ in evaluations] == [32, 64, 96]
    assert all(torch.isfinite(torch.as_tensor(value)) for _, value in evaluations)
    curve = trainer.evaluation.curve  # the start's evaluation too, before any training
    assert [point["env_steps"] for point in curve] == [0, 32, 64, 96]
    assert [point["return_mean"] for point in curve[1:]] == [value for _, value in evaluations]


def _train(algorithm: str, seed: int, log_dir) -> tuple[list, list]:
    logger = CSVLogger(exp_name="run", log_dir=str(log_dir))
    trainer = make_baseline_trainer(
        algorithm,
        "reacher",
        "speed",
        total_frames=64,
        frames_per_batch=32,
        optim_steps_per_batch=2,
        init_random_frames=32,
        batch_size=16,
        critic_cells=16,
        eval_interval=1,
        logger=logger,
        seed=seed,
        progress_bar=False,
    )
    torch.manual_seed(seed)  # the script's job: TorchRL's exploration draws from it
    trainer.train()
    params = [p.detach().clone() for p in trainer.loss_module.parameters()]
    return [point["return_mean"] for point in trainer.evaluation.curve], params


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_same_seed_same_numbers_and_the_global_rng_untouched(algorithm, tmp_path) -> None:
    torch.manual_seed(123)
    state = torch.get_rng_state()
    make_baseline_trainer(algorithm, "mountain_car", "standard", total_frames=32, seed=5)
    assert torch.equal(torch.get_rng_state(), state)  # building neither seeds nor draws
    returns, params = _train(algorithm, 3, tmp_path / "a")
    again, params_again = _train(algorithm, 3, tmp_path / "b")
    assert returns == again
    assert all(torch.equal(a, b) for a, b in zip(params, params_again, strict=True))
    other = make_baseline_trainer(algorithm, "mountain_car", "standard", total_frames=32, seed=4)
    first = make_baseline_trainer(algorithm, "mountain_car", "standard", total_frames=32, seed=5)
    assert not torch.equal(
        next(other.loss_module.parameters()), next(first.loss_module.parameters())
    )  # the weights come from the seed


def test_observation_norm_is_the_policy_normalizer() -> None:
    from tensordict import TensorDict

    from torchrl_opc.baselines import observation_norm
    from torchrl_opc.modules import PolicySpec

    spec = PolicySpec.for_env("hopper")
    obs = torch.randn(5, spec.obs_dim) * 3
    normalized = observation_norm(spec)(TensorDict(observation=obs, batch_size=[5]))
    assert torch.allclose(normalized["observation"], spec.normalize(obs))


def test_actor_has_the_compressed_policy_shape() -> None:
    trainer = make_baseline_trainer(
        "td3", "hopper", "forward", total_frames=32, init_random_frames=32, progress_bar=False
    )
    linear = [m for m in trainer.loss_module.actor_network.modules() if isinstance(m, SeedLinear)]
    assert [tuple(m.weight.shape) for m in linear] == [(1, 32, 11), (1, 32, 32), (1, 3, 32)]
    assert any(isinstance(m, torch.nn.ELU) for m in trainer.loss_module.actor_network.modules())


def test_seed_linear_is_each_seeds_layer_and_vmaps_floats() -> None:
    gen = torch.Generator().manual_seed(0)
    layers = [torch.nn.Linear(6, 4) for _ in range(3)]
    stacked = SeedLinear(layers)
    x = torch.randn(3, 2, 5, 6, generator=gen, requires_grad=True)
    y = stacked(x)
    assert y.shape == (3, 2, 5, 4)
    for s, layer in enumerate(layers):
        torch.testing.assert_close(y[s], layer(x[s]))
    flat = x.reshape(3, 10, 6)
    by_vmap = torch.vmap(torch.nn.functional.linear)(flat, stacked.weight, stacked.bias)
    torch.testing.assert_close(y.reshape(3, 10, 4), by_vmap)  # EnsembleModule's computation
    wide = SeedLinear([torch.nn.Linear(256, 256) for _ in range(2)])  # App. E's critic width
    w = torch.randn(2, 64, 256, generator=gen)
    torch.testing.assert_close(wide(w)[1], w[1] @ wide.weight[1].T + wide.bias[1])
    y[1].sum().backward()  # seed 1's output: seed 1's weights and inputs only
    assert stacked.weight.grad[[0, 2]].abs().sum() == 0 and stacked.weight.grad[1].abs().sum() > 0
    assert x.grad[[0, 2]].abs().sum() == 0


def test_stacked_over_seeds_keeps_the_structure() -> None:
    mlps = [torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ELU(), torch.nn.Linear(8, 2))]
    mlps.append(torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ELU(), torch.nn.Linear(8, 2)))
    copies = [TensorDictModule(mlp, ["x"], ["y"]) for mlp in mlps]
    stacked = stacked_over_seeds(copies)
    x = torch.randn(2, 7, 3)
    y = stacked(TensorDict(x=x, batch_size=[2, 7]))["y"]
    for s, copy in enumerate(copies):
        torch.testing.assert_close(y[s], copy(TensorDict(x=x[s], batch_size=[7]))["y"])
    assert isinstance(stacked.module[1], torch.nn.ELU)
    with pytest.raises(ValueError, match="one weight shape"):
        SeedLinear([torch.nn.Linear(3, 2), torch.nn.Linear(3, 4)])
    with pytest.raises(ValueError, match="nn.Linear layers"):
        stacked_over_seeds([TensorDictModule(torch.nn.ELU(), ["x"], ["y"])])
    with_norm = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.LayerNorm(4))
    with pytest.raises(ValueError, match="parameters in nn.Linear"):
        stacked_over_seeds([TensorDictModule(with_norm, ["x"], ["y"])])


def test_seed_replay_buffer_samples_what_each_seeds_own_torchrl_buffer_samples() -> None:
    seeds, steps = 3, 40
    data = TensorDict(
        x=torch.randn(seeds, steps, 2),
        next=TensorDict(r=torch.randn(seeds, steps, 1)),
        batch_size=[seeds, steps],
    )
    together = SeedReplayBuffer(30, 16, [torch.Generator().manual_seed(s) for s in range(seeds)])
    alone = [
        TensorDictReplayBuffer(
            storage=LazyTensorStorage(30), batch_size=16, generator=torch.Generator().manual_seed(s)
        )
        for s in range(seeds)
    ]
    for part in (slice(0, 15), slice(15, steps)):  # the second write wraps: 30 kept of 40
        together.extend(data[:, part])
        for s, buffer in enumerate(alone):
            buffer.extend(data[s, part])
        assert together.write_count == alone[0].write_count
        for _ in range(3):
            sample = together.sample(None)
            assert sample.shape == (seeds, 16)
            for s, buffer in enumerate(alone):
                expected = buffer.sample()
                assert torch.equal(sample[s]["x"], expected["x"])
                assert torch.equal(sample[s]["next", "r"], expected["next", "r"])
    with pytest.raises(ValueError, match="one row per seed"):
        together.extend(data[:2])


def test_unknown_algorithm() -> None:
    with pytest.raises(ValueError, match="algorithm must be one of"):
        make_baseline_trainer("ppo", "mountain_car", "standard", total_frames=10)


def _stacked(params) -> dict:
    """A loss's parameters (every one stacked over seeds), by name."""
    return {key: value.detach().clone() for key, value in params.items(True, True)}


def _small(algorithm: str, seed, **kwargs):
    return make_baseline_trainer(
        algorithm,
        "reacher",
        "speed",
        total_frames=64,
        init_random_frames=32,
        batch_size=8,
        critic_cells=16,
        evaluation_episodes=2,
        eval_interval=1,
        progress_bar=False,
        seed=seed,
        **kwargs,
    )


# where each loss keeps the seed dimension of its parameters: the critic copies come first
SEED_DIMS = {
    "actor_network_params": 0,
    "qvalue_network_params": 1,
    "target_qvalue_network_params": 1,
    "value_network_params": 0,
    "target_value_network_params": 0,
}


def _parameter_sets(loss) -> list[str]:
    return [name for name in SEED_DIMS if getattr(loss, name, None) is not None]


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_a_seed_set_starts_from_each_seeds_own_weights(algorithm) -> None:
    alone, together = _small(algorithm, 0).loss_module, _small(algorithm, [5, 0, 7]).loss_module
    assert len(_parameter_sets(alone)) >= 2  # the actor and the critic(s)
    for name in _parameter_sets(alone):
        a, b = _stacked(getattr(alone, name)), _stacked(getattr(together, name))
        assert a and a.keys() == b.keys()
        dim = SEED_DIMS[name]
        for key in a:  # seed 0 is copy 1 of the set
            assert torch.equal(b[key].select(dim, 1), a[key].select(dim, 0))
            assert not torch.equal(b[key].select(dim, 0), b[key].select(dim, 1))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_the_target_updater_is_associated_before_the_targets_are_written(algorithm) -> None:
    with warnings.catch_warnings():  # TorchRL warns when targets are read without an updater
        warnings.filterwarnings("error", "No target network updater", UserWarning)
        trainer = _small(algorithm, [0, 1])
    targets = [name for name in _parameter_sets(trainer.loss_module) if "target" in name]
    assert targets  # the critic's targets start as the critic copies' own weights
    loss = trainer.loss_module
    for name in targets:
        source, target = (_stacked(getattr(loss, n)) for n in (name.replace("target_", ""), name))
        assert target.keys() == source.keys()
        assert all(torch.equal(v, source[k]) for k, v in target.items())


def _replay_like(trainer, generator: torch.Generator):
    """A replay sample ``[S, B]`` of the trainer (its keys and shapes), random values."""
    batch = next(iter(trainer.collector))
    trainer.replay_buffer.extend(batch)
    sample = trainer.replay_buffer.sample(None)
    for key in ("observation", ("next", "observation"), "action", ("next", "reward")):
        sample[key] = torch.rand(sample[key].shape, generator=generator) * 2 - 1
    return sample


def _step(trainer, sample) -> dict:
    """One optimizer step of the trainer's loss on ``sample``; the parameters after it."""
    loss = trainer.loss_module
    torch.manual_seed(0)  # SAC's action samples, TD3's smoothing noise
    out = loss(sample.clone())
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    trainer.optimizer.zero_grad()
    total.backward()
    trainer.optimizer.step()
    return {name: _stacked(getattr(loss, name)) for name in _parameter_sets(loss)}


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_each_seed_learns_from_its_own_data_only(algorithm) -> None:
    torch.manual_seed(0)
    sample = _replay_like(_small(algorithm, [0, 1]), torch.Generator().manual_seed(0))
    first = _step(_small(algorithm, [0, 1]), sample)
    other = sample.clone()  # seed 1's data changed, seed 0's kept
    other["observation"][1] = -other["observation"][1]
    other["action"][1] = -other["action"][1]
    second = _step(_small(algorithm, [0, 1]), other)
    changed = False
    for name, params in first.items():
        dim = SEED_DIMS[name]
        for key, value in params.items():
            assert torch.equal(value.select(dim, 0), second[name][key].select(dim, 0))
            changed |= not torch.equal(value.select(dim, 1), second[name][key].select(dim, 1))
    assert changed  # seed 1 did learn from its own data


def test_a_seeds_update_in_a_set_is_its_update_alone() -> None:
    # DDPG: its loss draws no noise (SAC's and TD3's draw from the global RNG over the whole
    # set, so a seed's noise depends on the set: the docstring says so)
    torch.manual_seed(0)
    alone, together = _small("ddpg", 0), _small("ddpg", [5, 0, 7])
    sample = _replay_like(together, torch.Generator().manual_seed(1))
    for _ in range(3):  # Adam's state builds up: eps / S keeps each seed's step its own
        after_alone = _step(alone, sample[1:2])
        after_together = _step(together, sample)
    for name, params in after_alone.items():
        dim = SEED_DIMS[name]
        for key, value in params.items():
            torch.testing.assert_close(
                after_together[name][key].select(dim, 1), value.select(dim, 0), rtol=1e-5, atol=1e-6
            )


def test_each_seed_has_its_own_curve() -> None:
    torch.manual_seed(0)
    trainer = _small("ddpg", [3, 4])
    trainer.train()
    curves = trainer.evaluation.curves
    assert len(curves) == 2
    assert [p["env_steps"] for p in curves[0]] == [p["env_steps"] for p in curves[1]] == [0, 32, 64]
    assert trainer.collected_frames == 128  # 64 env steps per seed
    with pytest.raises(AttributeError, match="curves"):
        _ = trainer.evaluation.curve


@pytest.mark.parametrize(
    "seed,error", [([], TypeError), ([1, 1], ValueError), ("01", TypeError), ([-1], ValueError)]
)
def test_bad_seeds(seed, error) -> None:
    with pytest.raises(error, match="seed"):
        make_baseline_trainer("sac", "mountain_car", "standard", total_frames=32, seed=seed)


def _gsde(seed, **kwargs):
    return _small("sac", seed, gsde=True, **kwargs)


def _gsde_parts(trainer):
    """The collector's gSDE noise and the seeds' gSDE modules (the loss's actor shares them)."""
    noise, actor_net = trainer.collector.policy.module
    return noise, actor_net.module[1]


def test_gsde_acts_by_held_state_dependent_noise() -> None:
    trainer = _gsde([0, 1])
    policy, (noise, gsde) = trainer.collector.policy, _gsde_parts(trainer)
    obs_dim = PolicySpec.for_env("reacher").obs_dim
    obs = torch.rand(2, obs_dim, generator=torch.Generator().manual_seed(0)) * 2 - 1
    with set_exploration_type(ExplorationType.RANDOM):
        first = policy(TensorDict(observation=obs, batch_size=[2]))
        again = policy(TensorDict(observation=obs, batch_size=[2]))
        # an independent computation: tanh(mu + (sigma * eps) @ phi), scale |sigma * phi|
        for s in range(2):
            sigma = gsde.sigma(s)
            eps, phi, mu = first["_eps_gSDE"][s], first["gsde_features"][s], first["gsde_mean"][s]
            torch.testing.assert_close(first["action"][s], torch.tanh(mu + (sigma * eps) @ phi))
            torch.testing.assert_close(first["scale"][s], (sigma * phi).norm(dim=-1))
        assert torch.equal(first["action"], again["action"])  # the noise is held
        noise.resample()
        other = policy(TensorDict(observation=obs, batch_size=[2]))
    assert not torch.equal(other["action"], first["action"])
    assert torch.equal(other["gsde_mean"], first["gsde_mean"])
    # the evaluation's deterministic action is tanh(mu)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = TensorDict(observation=obs[:, None], batch_size=[2, 1])
        mean = trainer.loss_module.actor_network(td)
    torch.testing.assert_close(mean["action"][:, 0], torch.tanh(first["gsde_mean"]))


def test_gsde_noise_of_a_seed_is_its_own_and_resampled_every_collection() -> None:
    alone, together = SeedGSDENoise([0], 2, 4), SeedGSDENoise([5, 0, 7], 2, 4)
    for _ in range(2):
        assert torch.equal(alone.noise[0], together.noise[1])
        assert not torch.equal(together.noise[0], together.noise[1])
        alone.resample(), together.resample()
    torch.manual_seed(0)
    trainer = _gsde([0, 1])
    noise, gsde = _gsde_parts(trainer)
    used = []  # each collection's batch, and the noise and sigmas it was collected with

    def record(batch):
        sigmas = [gsde.sigma(s).detach() for s in range(2)]
        used.append((batch, noise.noise.clone(), sigmas))

    trainer.register_op("pre_steps_log", record)  # before the collection's updates
    trainer.train()
    assert len(used) == 2 and trainer.collected_frames == 128
    batch, matrices, sigmas = used[1]  # the first collection's actions are TorchRL's random ones
    for s, sigma in enumerate(sigmas):  # one matrix per seed, held over its 32 steps
        phi, mu = batch["gsde_features"][s], batch["gsde_mean"][s]
        expected = torch.tanh(mu + phi @ (sigma * matrices[s]).T)
        torch.testing.assert_close(batch["action"][s], expected)
    assert not torch.equal(used[0][1], matrices)  # resampled after each collection
    assert not torch.equal(noise.noise, matrices)


def test_gsde_seeds_learn_from_their_own_data_only() -> None:
    torch.manual_seed(0)
    sample = _replay_like(_gsde([0, 1]), torch.Generator().manual_seed(0))

    def sigma_gradients(batch):  # Adam's first step is +-lr whatever the gradient's size
        trainer = _gsde([0, 1])
        _step(trainer, batch)
        return _gsde_parts(trainer)[1].params_td["log_sigma"].grad.clone()

    first = sigma_gradients(sample)
    other = sample.clone()
    other["observation"][1] = -other["observation"][1]
    second = sigma_gradients(other)
    assert torch.equal(first[0], second[0]) and not torch.equal(first[1], second[1])
    assert bool((first != 0).any())
    with pytest.raises(ValueError, match="gsde is SAC's exploration"):
        _small("td3", 0, gsde=True)
    with pytest.raises(TypeError, match="gsde must be a bool"):
        _small("sac", 0, gsde=1)
