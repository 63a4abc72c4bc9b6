import pytest
import torch
from torch import nn

from torchrl_opc.modules.autoencoder import HIDDEN_SIZES, PolicyAutoencoder


def dataset(d: int = 40, p: int = 17, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(d, p, generator=gen) * torch.linspace(0.1, 5.0, p) + torch.arange(p)


def linears(seq: nn.Sequential) -> list[tuple[int, int]]:
    return [(m.in_features, m.out_features) for m in seq if isinstance(m, nn.Linear)]


@pytest.mark.parametrize("num_params,latent_dim", [(17, 1), (1000, 8), (3, 5)])
def test_architecture(num_params, latent_dim):
    ae = PolicyAutoencoder(num_params, latent_dim)
    assert HIDDEN_SIZES == (25, 10)
    assert linears(ae.encoder) == [(num_params, 25), (25, 10), (10, latent_dim)]
    assert linears(ae.decoder) == [(latent_dim, 10), (10, 25), (25, num_params)]
    for seq in (ae.encoder, ae.decoder):
        kinds = [type(m) for m in seq]
        assert kinds == [nn.Linear, nn.ELU, nn.Linear, nn.ELU, nn.Linear]  # outputs not activated


@pytest.mark.parametrize("batch", [(), (6,), (2, 3)])
def test_shapes(batch):
    ae = PolicyAutoencoder(17, 3)
    params = torch.randn(*batch, 17)
    assert ae.encode(params).shape == (*batch, 3)
    assert ae.decode(torch.randn(*batch, 3)).shape == (*batch, 17)
    assert ae(params).shape == (*batch, 17)


def test_from_dataset_statistics_and_round_trip():
    data = dataset()
    ae = PolicyAutoencoder.from_dataset(data, latent_dim=2)
    torch.testing.assert_close(ae.param_mean, data.mean(0))
    torch.testing.assert_close(ae.param_std, data.std(0, correction=0))
    z = ae.standardize(data)
    torch.testing.assert_close(z.mean(0), torch.zeros(17), atol=1e-5, rtol=0)
    torch.testing.assert_close(z.std(0, correction=0), torch.ones(17), atol=1e-5, rtol=0)
    torch.testing.assert_close(ae.unstandardize(z), data)
    # the decoder output is unstandardized: decode = unstandardize(decoder(.))
    latent = torch.randn(5, 2)
    torch.testing.assert_close(ae.decode(latent), ae.decoder(latent) * ae.param_std + ae.param_mean)
    torch.testing.assert_close(ae(data), ae.decode(ae.encoder(z)))


def test_constant_coordinate_gets_unit_std():
    data = dataset()
    data[:, 4] = 7.0
    ae = PolicyAutoencoder(17, 2).set_standardization(data)
    assert ae.param_std[4].item() == 1.0 and ae.param_mean[4].item() == pytest.approx(7.0)
    assert torch.isfinite(ae.standardize(data)).all()
    single = PolicyAutoencoder.from_dataset(data[:1], 2)  # D = 1: all constant
    assert (single.param_std == 1).all()


def test_constructor_statistics_and_state_dict():
    mean, std = torch.arange(4.0), torch.full((4,), 2.0)
    ae = PolicyAutoencoder(4, 1, param_mean=mean, param_std=std)
    torch.testing.assert_close(ae.standardize(torch.full((4,), 2.0)), (2.0 - mean) / 2.0)
    only_mean = PolicyAutoencoder(4, 1, param_mean=mean)
    assert (only_mean.param_std == 1).all()
    other = PolicyAutoencoder(4, 1)
    other.load_state_dict(ae.state_dict())
    torch.testing.assert_close(other.param_mean, mean)
    torch.testing.assert_close(other.param_std, std)
    x = torch.randn(3, 4)
    torch.testing.assert_close(other(x), ae(x))


def test_gradients_reach_all_weights():
    ae = PolicyAutoencoder.from_dataset(dataset(), 2)
    ae(dataset(seed=1)).pow(2).mean().backward()
    for name, p in ae.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert not ae.param_mean.requires_grad and not ae.param_std.requires_grad


def test_float64():
    ae = PolicyAutoencoder.from_dataset(dataset().double(), 2).double()
    assert ae(dataset().double()).dtype == torch.float64


@pytest.mark.parametrize(
    "kwargs,exc,match",
    [
        ({"num_params": 0, "latent_dim": 2}, ValueError, "num_params"),
        ({"num_params": 4.0, "latent_dim": 2}, ValueError, "num_params"),
        ({"num_params": 4, "latent_dim": 0}, ValueError, "latent_dim"),
        ({"num_params": 4, "latent_dim": True}, ValueError, "latent_dim"),
        ({"num_params": 4, "latent_dim": 2, "param_mean": [0.0] * 4}, TypeError, "param_mean"),
        (
            {"num_params": 4, "latent_dim": 2, "param_mean": torch.zeros(3)},
            ValueError,
            "param_mean",
        ),
        ({"num_params": 4, "latent_dim": 2, "param_std": torch.zeros(4)}, ValueError, "param_std"),
        (
            {"num_params": 4, "latent_dim": 2, "param_std": torch.full((4,), float("nan"))},
            ValueError,
            "param_std",
        ),
    ],
)
def test_bad_constructor(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        PolicyAutoencoder(**kwargs)


def test_bad_inputs():
    ae = PolicyAutoencoder(4, 2)
    with pytest.raises(ValueError, match="params"):
        ae.encode(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="params"):
        ae(torch.zeros(3, 4, dtype=torch.int64))
    with pytest.raises(TypeError, match="params"):
        ae([0.0] * 4)
    with pytest.raises(ValueError, match="latent"):
        ae.decode(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="params"):
        ae.set_standardization(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="params"):
        ae.set_standardization(torch.zeros(0, 4))
    with pytest.raises(ValueError, match="params"):
        ae.set_standardization(torch.full((2, 4), float("inf")))
    with pytest.raises(TypeError, match="params"):
        PolicyAutoencoder.from_dataset([[0.0]], 1)
    with pytest.raises(ValueError, match="params"):
        PolicyAutoencoder.from_dataset(torch.zeros(4), 1)


@pytest.mark.parametrize("hidden_sizes", [(25, 10), (64, 16)])
def test_reconstructions_lie_in_a_subspace_of_the_last_hidden_width(hidden_sizes) -> None:
    """The decoder's last layer is linear: 500 decoded codes span an affine subspace of
    dimension the last decoder width (the first hidden size), far below num_params."""
    torch.manual_seed(0)
    ae = PolicyAutoencoder(300, latent_dim=8, hidden_sizes=hidden_sizes).double()
    assert [m.out_features for m in ae.decoder if isinstance(m, torch.nn.Linear)] == [
        *reversed(hidden_sizes),
        300,
    ]
    with torch.no_grad():
        decoded = ae.decode(torch.randn(500, 8, dtype=torch.float64) * 3)
    rank = torch.linalg.matrix_rank(decoded - decoded.mean(0), rtol=1e-9)
    assert rank == hidden_sizes[0]
    with pytest.raises(ValueError, match="hidden_sizes"):
        PolicyAutoencoder(300, 2, hidden_sizes=(25, 0))
    with pytest.raises(TypeError, match="hidden_sizes"):
        PolicyAutoencoder(300, 2, hidden_sizes=25)
