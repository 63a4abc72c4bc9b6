"""Tests of LatentDecoderActor: decoded codes act like the policies they decode to."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector

from torchrl_opc.envs import make_env
from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicySpec

SPEC = PolicySpec.for_env("mountain_car")


@pytest.fixture
def autoencoder() -> PolicyAutoencoder:
    return PolicyAutoencoder(SPEC.num_params, latent_dim=3)


def _reference_actions(autoencoder, codes, observation):
    """Each code decoded into a standalone PolicyMLP, acting on its own states."""
    from torchrl_opc.modules import PolicyPopulation

    params = autoencoder.decode(codes).detach()
    actions = []
    for i in range(len(codes)):
        mlp = PolicyPopulation(SPEC, params).to_module(i)
        actions.append(mlp(observation[i])[0])
    return torch.stack(actions)


def test_one_code_rolls_out_like_its_decoded_policy(autoencoder) -> None:
    z = torch.randn(3)
    actor = LatentDecoderActor(autoencoder, SPEC, z)
    rollout = make_env("mountain_car", num_envs=1, seed=0).rollout(20, actor)
    expected = _reference_actions(autoencoder, z[None], rollout["observation"])
    torch.testing.assert_close(rollout["action"], expected)


def test_generation_of_codes_is_policy_major(autoencoder) -> None:
    codes = torch.randn(4, 3)
    actor = LatentDecoderActor(autoencoder, SPEC)
    actor.set_latent(codes)
    obs = torch.rand(8, 2) * torch.tensor([1.8, 0.14]) - torch.tensor([1.2, 0.07])
    out = actor(TensorDict(observation=obs, batch_size=[8]))["action"]
    expected = _reference_actions(autoencoder, codes, obs.view(4, 2, 2)).reshape(8, 1)
    torch.testing.assert_close(out, expected)
    assert torch.equal(actor.latent, codes)


def test_codes_from_the_tensordict(autoencoder) -> None:
    codes = torch.randn(5, 3)
    obs = torch.zeros(5, 2)
    actor = LatentDecoderActor(autoencoder, SPEC)
    out = actor(TensorDict(observation=obs, latent=codes, batch_size=[5]))["action"]
    expected = _reference_actions(autoencoder, codes, obs[:, None]).reshape(5, 1)
    torch.testing.assert_close(out, expected)


def test_any_decoder_module_and_custom_keys() -> None:
    decoder = nn.Linear(2, SPEC.num_params)
    actor = LatentDecoderActor(decoder, SPEC, torch.zeros(2), in_keys=["obs"], out_keys=["act"])
    out = actor(TensorDict(obs=torch.zeros(3, 2), batch_size=[3]))
    assert out["act"].shape == (3, 1)


def test_runs_in_torchrl_collector(autoencoder) -> None:
    actor = LatentDecoderActor(autoencoder, SPEC, torch.zeros(3))
    collector = Collector(
        lambda: make_env("mountain_car", num_envs=1, seed=0),
        actor,
        frames_per_batch=16,
        total_frames=32,
        auto_register_policy_transforms=False,
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["action"].shape[-1] == 1


def test_bad_input(autoencoder) -> None:
    actor = LatentDecoderActor(autoencoder, SPEC)
    with pytest.raises(RuntimeError, match="no latent codes"):
        actor(TensorDict(observation=torch.zeros(1, 2), batch_size=[1]))
    with pytest.raises(ValueError, match=r"latent must be a \[B, latent_dim\] tensor"):
        actor.set_latent(torch.zeros(2, 2, 3))
    with pytest.raises(ValueError, match="the decoder must map"):
        LatentDecoderActor(nn.Linear(3, 10), SPEC, torch.zeros(3))
    with pytest.raises(TypeError, match="decoder must be an nn.Module"):
        LatentDecoderActor(lambda z: z, SPEC)


def test_state_dict_round_trip_into_a_fresh_actor():
    """The decoder's weights and the codes travel; the decoded population is derived, not state
    (it was ``population.params``, which a fresh actor could not load)."""
    torch.manual_seed(0)
    spec = PolicySpec.for_env("mountain_car")
    actor = LatentDecoderActor(PolicyAutoencoder(spec.num_params, 2), spec, torch.randn(3, 2))
    state = actor.state_dict()
    assert not any(key.startswith("population") for key in state)
    fresh = LatentDecoderActor(PolicyAutoencoder(spec.num_params, 2), spec)
    fresh.load_state_dict(state)
    assert torch.equal(fresh.latent, actor.latent)
    assert torch.equal(fresh.population.params, actor.population.params)  # decoded again
    td = TensorDict(observation=torch.zeros(3, spec.obs_dim), batch_size=[3])
    assert torch.equal(fresh(td.clone())["action"], actor(td.clone())["action"])
    empty = LatentDecoderActor(PolicyAutoencoder(spec.num_params, 2), spec)
    fresh.load_state_dict(empty.state_dict())  # a state without codes
    assert fresh.latent is None and fresh.population is None
