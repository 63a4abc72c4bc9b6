"""Smoke tests of the SAC / TD3 / DDPG baselines built from TorchRL's trainers and losses."""

from __future__ import annotations

import pytest
import torch
from torchrl.record.loggers import CSVLogger

from torchrl_opc.baselines import ALGORITHMS, make_baseline_trainer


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
    linear = [
        m for m in trainer.loss_module.actor_network.modules() if isinstance(m, torch.nn.Linear)
    ]
    assert [(m.in_features, m.out_features) for m in linear] == [(11, 32), (32, 32), (32, 3)]
    assert any(isinstance(m, torch.nn.ELU) for m in trainer.loss_module.actor_network.modules())


def test_unknown_algorithm() -> None:
    with pytest.raises(ValueError, match="algorithm must be one of"):
        make_baseline_trainer("ppo", "mountain_car", "standard", total_frames=10)
