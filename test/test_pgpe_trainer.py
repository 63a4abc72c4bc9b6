"""Tests of PGPE on TorchRL's Trainer: fitness from batches, surrogate gradient, exact resume."""

from __future__ import annotations

import re

import pytest
import torch
from tensordict import TensorDict
from torchrl.record.loggers import CSVLogger

from torchrl_opc import trainers
from torchrl_opc._io import pack_checked, unpack_checked
from torchrl_opc.collectors import GenerationCollector
from torchrl_opc.data import MASK_KEY
from torchrl_opc.envs import make_env
from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicySpec
from torchrl_opc.objectives import PGPELoss, episode_returns
from torchrl_opc.optim import PGPE, fitness_shaping, pgpe_gradients
from torchrl_opc.trainers import PGPETrainer, evaluate_latents, latent_warm_start
from torchrl_opc.trainers.pgpe import CHECKPOINT_FORMAT, CHECKPOINT_VERSION

SPEC = PolicySpec.for_env("mountain_car")


def _batch(reward, mask) -> TensorDict:
    slots, steps = reward.shape
    return TensorDict(
        {("next", "reward"): reward[..., None], MASK_KEY: mask},
        batch_size=[slots, steps],
    )


def test_pgpe_loss_moved_to_objectives_and_exposes_its_keys() -> None:
    with pytest.raises(AttributeError, match="has no attribute 'PGPELoss'"):
        trainers.PGPELoss  # noqa: B018  (the old path is gone: torchrl_opc.objectives)
    loss_fn = PGPELoss(PGPE(2, 4, seed=0))
    assert loss_fn.in_keys == [("next", "reward"), MASK_KEY]
    assert loss_fn.out_keys == [
        "loss_pgpe",
        "fitness_mean",
        "fitness_max",
        "stdev_mean",
        "episode_steps",
    ]
    loss_fn.set_keys(mask="mask")
    assert loss_fn.in_keys == [("next", "reward"), "mask"]


def test_episode_returns_sum_the_valid_steps() -> None:
    gen = torch.Generator().manual_seed(0)
    reward = torch.randn(6, 30, generator=gen)
    lengths = torch.randint(1, 31, (6,), generator=gen)
    mask = torch.arange(30) < lengths[:, None]
    returns, counted = episode_returns(_batch(reward, mask))
    for slot in range(6):
        assert returns[slot].item() == pytest.approx(reward[slot, : lengths[slot]].sum().item())
    assert torch.equal(counted, lengths)
    own_key = _batch(reward, mask).rename_key_(MASK_KEY, "valid")  # a user's own key
    assert torch.equal(episode_returns(own_key, mask_key="valid")[0], returns)


def test_generations_match_gymnasium_style_loops() -> None:
    """A generation batch: each slot one episode from a reset, then frozen (zero-padded)."""
    spec = SPEC
    actor = LatentDecoderActor(PolicyAutoencoder(spec.num_params, 2), spec, torch.randn(3, 2))
    collector = GenerationCollector(
        make_env("mountain_car", "standard", num_envs=3, seed=0),
        actor,
        max_steps=999,
        generations=1,
    )
    (batch,) = list(collector)
    assert "mask" not in batch.keys()  # the valid steps once, as TorchRL's ("collector", "mask")
    returns, lengths = episode_returns(batch)
    env = make_env("mountain_car", "standard", num_envs=3, seed=0)
    rollout = env.rollout(999, actor, break_when_any_done=False)
    done = rollout["next", "done"].squeeze(-1).long()
    first = (done.cumsum(1) - done) == 0  # steps of each slot's first episode
    torch.testing.assert_close(returns, (rollout["next", "reward"].squeeze(-1) * first).sum(1))
    assert torch.equal(lengths, first.sum(1))
    assert len(collector) == 0 and collector.state_dict()["generation"] == 1


def test_loss_gradient_is_minus_the_pgpe_step() -> None:
    pgpe = PGPE(3, 4, seed=1)
    pgpe.ask()
    reward = torch.randn(8, 10)  # 4 solutions x 2 episodes each
    out = PGPELoss(pgpe, episodes_per_solution=2)(_batch(reward, torch.ones(8, 10, dtype=bool)))
    out["loss_pgpe"].backward()
    fitness = reward.sum(1).view(4, 2).mean(1)
    shaped = fitness_shaping(fitness, "centered_ranking").view(-1, 2)
    g_center, g_stdev = pgpe_gradients(pgpe._noise, shaped[:, 0], shaped[:, 1], pgpe.stdev.detach())
    torch.testing.assert_close(pgpe.center.grad, -g_center)
    torch.testing.assert_close(pgpe.stdev.grad, -g_stdev)
    assert out["fitness_max"] == fitness.max()
    with pytest.raises(ValueError, match="the batch must be"):
        PGPELoss(pgpe)(_batch(reward, torch.ones(8, 10, dtype=bool)))


def _trainer(generations, path=None, pgpe_seed=0, logger=None, max_steps=30):
    torch.manual_seed(0)
    autoencoder = PolicyAutoencoder(SPEC.num_params, latent_dim=2)
    pgpe = PGPE(2, 4, seed=pgpe_seed)
    trainer = PGPETrainer(
        pgpe,
        LatentDecoderActor(autoencoder, SPEC),
        make_env("mountain_car", "standard", num_envs=4, seed=0),
        generations=generations,
        max_steps=max_steps,
        save_trainer_file=path,
        logger=logger,
        progress_bar=False,
    )
    return trainer, pgpe


def test_trainer_matches_ask_tell_on_the_same_episodes() -> None:
    trainer, pgpe = _trainer(3)
    trainer.train()
    # the same generations by hand: same seeds, same codes, same env seeding per generation
    torch.manual_seed(0)
    autoencoder = PolicyAutoencoder(SPEC.num_params, latent_dim=2)
    manual = PGPE(2, 4, seed=0)
    actor = LatentDecoderActor(autoencoder, SPEC)
    env = make_env("mountain_car", "standard", num_envs=4, seed=0)
    for generation in range(3):
        env.set_seed(generation)
        manual.tell(evaluate_latents(actor, env, manual.ask(), max_steps=30)[0])
    torch.testing.assert_close(pgpe.center, manual.center)
    torch.testing.assert_close(pgpe.stdev, manual.stdev)


def test_resume_after_interruption_is_exact(tmp_path) -> None:
    straight, straight_pgpe = _trainer(4)
    straight.train()

    path = tmp_path / "ckpt"
    crashing, crashing_pgpe = _trainer(4, path)

    def crash():
        if crashing_pgpe.generation == 3:
            raise KeyboardInterrupt

    crashing.register_op("post_steps", crash)
    with pytest.raises(KeyboardInterrupt):
        crashing.train()

    resumed, resumed_pgpe = _trainer(4, path, pgpe_seed=77)
    resumed.load_from_file(path)
    assert resumed_pgpe.generation == 2  # the last checkpoint before the crash
    resumed.train()
    assert resumed_pgpe.generation == 4
    assert torch.equal(resumed_pgpe.center, straight_pgpe.center)
    assert torch.equal(resumed_pgpe.stdev, straight_pgpe.stdev)
    assert resumed.collected_frames == straight.collected_frames == 4 * 120


def test_checkpoint_holds_the_optimizer_state_once_and_reads_older_ones(tmp_path) -> None:
    """No trainer ``optimizer`` entry (PGPE's optimizers are in the loss module's state)."""
    straight, straight_pgpe = _trainer(4)
    straight.train()
    path = tmp_path / "ckpt"
    first, first_pgpe = _trainer(2, path)
    first.train()
    record = torch.load(path, weights_only=True)
    state = unpack_checked(path, record, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, "a", "b")
    assert "optimizer" not in state and "episode_steps_log" not in state
    assert set(state["loss_module"]["pgpe._extra_state"]) >= {"center_optimizer"}
    # a checkpoint of the previous layout: the center's Adam also under "optimizer",
    # and the env steps in an "episode_steps_log" hook
    state["optimizer"] = first_pgpe.center_optimizer.state_dict()
    state["episode_steps_log"] = {"env_steps": first.collected_frames}
    old = tmp_path / "old"
    torch.save(pack_checked(CHECKPOINT_FORMAT, CHECKPOINT_VERSION, state), old)
    resumed, resumed_pgpe = _trainer(4, old, pgpe_seed=5)
    resumed.load_from_file(old)
    resumed.train()
    assert torch.equal(resumed_pgpe.center, straight_pgpe.center)
    assert torch.equal(resumed_pgpe.stdev, straight_pgpe.stdev)
    assert resumed.collected_frames == straight.collected_frames


def test_progress_bar_counts_generations_and_finishes(capsys, monkeypatch) -> None:
    autoencoder = PolicyAutoencoder(SPEC.num_params, latent_dim=2)

    def trained() -> str:
        PGPETrainer(
            PGPE(2, 4, seed=0),
            LatentDecoderActor(autoencoder, SPEC),
            make_env("mountain_car", "standard", num_envs=4, seed=0),
            generations=3,
            max_steps=10,
        ).train()
        return capsys.readouterr().err

    err = trained()  # stderr is no terminal here (a log file): plain lines, no bar
    assert "3/3" not in err and "\r" not in err
    assert re.search(r"^\[pgpe\] 3 / 3 generations, \d+:\d\d elapsed, ETA 0:00", err, re.M)
    monkeypatch.setattr("torchrl_opc._progress.interactive", lambda: True)  # as on a terminal
    err = trained()
    assert "pgpe" in err and "3/3" in err and "generations" in err


def test_logs_every_generation(tmp_path) -> None:
    logger = CSVLogger(exp_name="pgpe", log_dir=str(tmp_path))
    trainer, _ = _trainer(3, logger=logger)
    trainer.train()
    rows = (tmp_path / "pgpe" / "scalars" / "fitness_max.csv").read_text().splitlines()
    assert len(rows) == 3
    steps = (tmp_path / "pgpe" / "scalars" / "env_steps.csv").read_text().splitlines()
    assert [int(float(row.split(",")[1])) for row in steps] == [120, 240, 360]  # 4 slots x 30


def test_warm_start_returns_the_best_code() -> None:
    autoencoder = PolicyAutoencoder(SPEC.num_params, latent_dim=3)
    actor = LatentDecoderActor(autoencoder, SPEC)
    encoded = torch.tensor([[-1.0, 0.0, 2.0], [1.0, 0.5, 3.0]])
    env = make_env("mountain_car", "standard", num_envs=10, seed=0)
    best, codes, returns, steps = latent_warm_start(
        actor, env, encoded, 40, generator=torch.Generator().manual_seed(0)
    )
    assert codes.shape == (10, 3) and returns.shape == (10,)
    assert ((codes >= encoded.min(0).values) & (codes <= encoded.max(0).values)).all()
    assert torch.equal(best, codes[returns.argmax()])
    fresh_env = make_env("mountain_car", "standard", num_envs=10, seed=0)
    again, lengths = evaluate_latents(actor, fresh_env, codes, 40)
    torch.testing.assert_close(again, returns)
    assert steps == lengths.sum() == 400  # no random car reaches the goal in 40 steps
