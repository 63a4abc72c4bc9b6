"""Tests of PGPE: gradient estimator (eq. 4, symmetric sampling), optimizer behavior, resume."""

from __future__ import annotations

import pytest
import torch

from torchrl_opc.optim import PGPE, fitness_shaping, pgpe_gradients


def test_fitness_shaping() -> None:
    f = torch.tensor([5.0, 1.0, 3.0, 2.0, 4.0])
    ranked = fitness_shaping(f, "centered_ranking")
    assert ranked.tolist() == [0.5, -0.5, 0.0, -0.25, 0.25]
    normed = fitness_shaping(f, "normalize")
    torch.testing.assert_close(normed, (f - 3) / f.std())
    assert fitness_shaping(torch.ones(4), "normalize").eq(0).all()
    assert fitness_shaping(f, "none") is f
    with pytest.raises(ValueError, match="fitness_shaping must be one of"):
        fitness_shaping(f, "rank")


def _mc_gradients(fitness_fn, center, stdev, pairs=400_000, seed=0):
    gen = torch.Generator().manual_seed(seed)
    noise = torch.randn(pairs, len(center), generator=gen, dtype=torch.float64) * stdev
    return pgpe_gradients(noise, fitness_fn(center + noise), fitness_fn(center - noise), stdev)


def test_center_gradient_of_a_linear_fitness() -> None:
    # f(x) = a.x: E[eps (a.eps)] = sigma^2 * a, and sigma gets no push (pair means are constant)
    a = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    stdev = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    g_center, g_stdev = _mc_gradients(lambda x: x @ a, torch.zeros(3, dtype=torch.float64), stdev)
    torch.testing.assert_close(g_center, stdev**2 * a, rtol=0.02, atol=0)
    torch.testing.assert_close(g_stdev, torch.zeros(3, dtype=torch.float64), rtol=0, atol=1e-12)


@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_stdev_gradient_of_a_quadratic(sign) -> None:
    # f = sign * ||x||^2 at the center 0: pair mean - baseline = sign * (||eps||^2 - E||eps||^2),
    # E[(||eps||^2 - E||eps||^2)(eps_d^2 - s_d^2)] / s_d = Var(eps_d^2) / s_d = 2 s_d^3
    stdev = torch.tensor([0.5, 1.0], dtype=torch.float64)
    _, g_stdev = _mc_gradients(
        lambda x: sign * (x**2).sum(-1), torch.zeros(2, dtype=torch.float64), stdev
    )
    torch.testing.assert_close(g_stdev, sign * 2 * stdev**3, rtol=0.03, atol=0)


@pytest.mark.parametrize("shaping", ["centered_ranking", "normalize", "none"])
def test_stdev_shrinks_at_a_maximum_and_grows_on_a_convex_fitness(shaping) -> None:
    concave = PGPE(3, 8, stdev_init=1.0, stdev_lr=0.1, fitness_shaping=shaping, seed=1)
    convex = PGPE(3, 8, stdev_init=1.0, stdev_lr=0.1, fitness_shaping=shaping, seed=1)
    for _ in range(100):
        x = concave.ask()
        concave.tell(-(x**2).sum(-1))
        x = convex.ask()
        convex.tell((x**2).sum(-1))
    assert (concave.stdev < 0.3).all(), concave.stdev
    # convex: the search widens (with raw fitnesses the widest dim takes over ||x||^2)
    assert convex.stdev.norm() > 1.3 * 3**0.5, convex.stdev


@pytest.mark.parametrize(
    "target", [torch.zeros(5), torch.tensor([3.0, -1.0, 0.5, 2.0, -4.0])], ids=["sphere", "shifted"]
)
def test_converges_on_quadratics(target) -> None:
    pgpe = PGPE(5, 8, center_init=1.0, stdev_init=1.0, center_lr=0.1, stdev_lr=0.1, seed=0)
    scale = torch.tensor([1.0, 2.0, 0.5, 1.0, 3.0])
    for _ in range(500):
        x = pgpe.ask()
        pgpe.tell(-(scale * (x - target) ** 2).sum(-1))
    torch.testing.assert_close(pgpe.center.detach(), target, rtol=0, atol=0.1)


def test_ask_is_symmetric_and_stable_until_tell() -> None:
    pgpe = PGPE(4, 6, center_init=torch.arange(4.0), seed=0)
    x = pgpe.ask()
    assert x.shape == (6, 4)
    torch.testing.assert_close((x[0::2] + x[1::2]) / 2, torch.arange(4.0).expand(3, 4))
    assert torch.equal(pgpe.ask(), x)
    pgpe.tell(torch.randn(6))
    assert not torch.equal(pgpe.ask(), x)


def test_stdev_change_is_capped_and_learning_rates_decay() -> None:
    pgpe = PGPE(2, 8, stdev_lr=100.0, max_stdev_change=0.2, lr_decay=0.9, seed=0)
    for generation in range(1, 6):
        before = pgpe.stdev.detach().clone()
        x = pgpe.ask()
        pgpe.tell((x**2).sum(-1))
        ratio = pgpe.stdev.detach() / before
        assert ((ratio <= 1.2 + 1e-6) & (ratio >= 0.8 - 1e-6)).all()
        assert pgpe.center_optimizer.param_groups[0]["lr"] == pytest.approx(0.1 * 0.9**generation)
        assert pgpe.stdev_optimizer.param_groups[0]["lr"] == pytest.approx(100 * 0.9**generation)


def test_center_uses_adam_with_low_first_moment_decay() -> None:
    pgpe = PGPE(3, 4)
    assert isinstance(pgpe.center_optimizer, torch.optim.Adam)
    assert pgpe.center_optimizer.param_groups[0]["betas"] == (0.1, 0.999)


def test_state_dict_resumes_exactly() -> None:
    def fitness(x):
        return -((x - 2) ** 2).sum(-1)

    straight = PGPE(3, 8, seed=5, lr_decay=0.99)
    for _ in range(20):
        straight.tell(fitness(straight.ask()))

    first = PGPE(3, 8, seed=5, lr_decay=0.99)
    for _ in range(10):
        first.tell(fitness(first.ask()))
    first.ask()  # a pending population is part of the state
    resumed = PGPE(3, 8, seed=123, center_init=-7.0, lr_decay=0.99)
    resumed.load_state_dict(first.state_dict())
    for _ in range(10):
        resumed.tell(fitness(resumed.ask()))
    assert torch.equal(resumed.center, straight.center)
    assert torch.equal(resumed.stdev, straight.stdev)
    assert resumed.generation == 20


def test_same_seed_same_numbers() -> None:
    runs = []
    for _ in range(2):
        pgpe = PGPE(2, 8, seed=3)
        for _ in range(5):
            pgpe.tell(-(pgpe.ask() ** 2).sum(-1))
        runs.append(pgpe.center.detach().clone())
    assert torch.equal(*runs)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="popsize must be even"):
        PGPE(2, 7)
    with pytest.raises(ValueError, match="dim"):
        PGPE(0, 8)
    with pytest.raises(ValueError, match="stdev_init"):
        PGPE(2, 8, stdev_init=0.0)
    with pytest.raises(ValueError, match=r"center_init must be a float or a \[2\] tensor"):
        PGPE(2, 8, center_init=torch.zeros(3))
    with pytest.raises(ValueError, match="lr_decay"):
        PGPE(2, 8, lr_decay=1.5)
    pgpe = PGPE(2, 8)
    with pytest.raises(RuntimeError, match="before ask"):
        pgpe.tell(torch.zeros(8))
    pgpe.ask()
    with pytest.raises(ValueError, match="fitness must be 8 finite values"):
        pgpe.tell(torch.zeros(6))
    with pytest.raises(ValueError, match="fitness must be 8 finite values"):
        pgpe.tell(torch.full((8,), float("nan")))
