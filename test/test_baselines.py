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
    rows = (tmp_path / "run" / "scalars" / "total_r_evaluation.csv").read_text().splitlines()
    assert len(rows) == 3 and all(
        torch.isfinite(torch.tensor(float(r.split(",")[1]))) for r in rows
    )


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
