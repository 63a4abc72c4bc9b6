import math

import numpy as np
import pytest
import torch

from torchrl_opc.objectives import (
    effective_sample_size,
    functional,
    knn_indices,
    knn_kl_divergence,
    trajectory_log_weights,
    two_sample_knn_kl_divergence,
)

# ---------------------------------------------------------------- references


def brute_knn(x: np.ndarray, k: int) -> np.ndarray:
    """Self first, then the k - 1 nearest other points, brute force in float64."""
    x = np.asarray(x, dtype=np.float64)
    out = []
    for i in range(len(x)):
        d = [float(np.sum((x[i] - x[j]) ** 2)) for j in range(len(x))]
        others = sorted((j for j in range(len(x)) if j != i), key=lambda j: d[j])
        out.append([i] + others[: k - 1])
    return np.array(out, dtype=np.int64)


def reference_kl(x: np.ndarray, log_w: np.ndarray, k: int) -> float:
    """Eq. 1 literally: exponentiate, normalize, loop."""
    n = len(x)
    wbar = [math.exp(v) for v in log_w]
    w = [v / sum(wbar) for v in wbar]
    nbrs = brute_knn(x, k)
    total = 0.0
    for i in range(n):
        total += math.log((k / n) / sum(w[j] for j in nbrs[i]))
    return total / n


def reference_log_weights(target: np.ndarray, behavior: np.ndarray) -> np.ndarray:
    out = []
    for j in range(target.shape[1]):
        num = sum(math.exp(v) for v in target[:, j])
        den = sum(math.exp(v) for v in behavior[:, j])
        out.append(math.log(num) - math.log(den))
    return np.array(out)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ---------------------------------------------------------------- knn_indices


@pytest.mark.parametrize("backend", ["tree", "torch"])
@pytest.mark.parametrize("n,d,k", [(30, 2, 1), (40, 3, 5), (25, 11, 25), (60, 1, 7)])
def test_knn_indices_match_brute_force(n, d, k, backend):
    x = torch.randn(n, d, generator=gen(n + d + k), dtype=torch.float64)
    idx = knn_indices(x, k, backend=backend)
    assert idx.dtype == torch.int64 and idx.shape == (n, k)
    np.testing.assert_array_equal(idx.numpy(), brute_knn(x.numpy(), k))


@pytest.mark.parametrize("backend", ["tree", "torch"])
def test_knn_indices_float32_uses_exact_float64_search(backend):
    x = (torch.randn(200, 11, generator=gen(1), dtype=torch.float64) * 50).float()
    np.testing.assert_array_equal(
        knn_indices(x, 6, backend=backend).numpy(), brute_knn(x.double().numpy(), 6)
    )


def test_knn_indices_on_device_search_equals_the_tree_across_chunks(monkeypatch):
    """The on-device search, over many row chunks, finds the tree's neighbors."""
    monkeypatch.setattr(functional, "_KNN_BLOCK_BYTES", 8 * 700 * 3)  # 3 rows per chunk
    x = torch.randn(700, 4, generator=gen(5))
    assert torch.equal(knn_indices(x, 9, backend="torch"), knn_indices(x, 9, backend="tree"))


@pytest.mark.parametrize("backend", ["tree", "torch"])
def test_knn_indices_self_first_with_duplicates(backend):
    x = torch.zeros(6, 2)  # all at distance 0 of each other
    idx = knn_indices(x, 3, backend=backend)
    assert (idx[:, 0] == torch.arange(6)).all()
    assert all(len(set(row)) == 3 for row in idx.tolist())


def test_knn_indices_bad_backend():
    with pytest.raises(ValueError, match="backend must be one of"):
        knn_indices(torch.zeros(5, 2), 2, backend="faiss")


@pytest.mark.parametrize(
    "particles,k,exc,match",
    [
        ([[0.0, 1.0]], 1, TypeError, "particles"),
        (torch.zeros(5), 1, ValueError, "particles"),
        (torch.zeros(5, 2, dtype=torch.int64), 1, ValueError, "particles"),
        (torch.tensor([[0.0], [float("nan")]]), 1, ValueError, "particles"),
        (torch.zeros(5, 2), 0, ValueError, "k"),
        (torch.zeros(5, 2), 6, ValueError, "k"),
        (torch.zeros(5, 2), 2.0, TypeError, "k"),
        (torch.zeros(5, 2), True, TypeError, "k"),
    ],
)
def test_knn_indices_bad_input(particles, k, exc, match):
    with pytest.raises(exc, match=match):
        knn_indices(particles, k)


# ---------------------------------------------------------------- knn_kl_divergence


@pytest.mark.parametrize(
    "seed,n,d,k", [(0, 20, 2, 3), (1, 35, 4, 1), (2, 50, 3, 10), (3, 15, 1, 15)]
)
def test_kl_matches_reference(seed, n, d, k):
    x = torch.randn(n, d, generator=gen(seed), dtype=torch.float64)
    log_w = torch.randn(n, generator=gen(seed + 100), dtype=torch.float64) * 2 + 3
    got = knn_kl_divergence(x, log_w, k)
    assert got.dtype == torch.float64 and got.shape == ()
    assert got.item() == pytest.approx(reference_kl(x.numpy(), log_w.numpy(), k), rel=1e-10)
    # float32 agrees to float32 precision
    got32 = knn_kl_divergence(x.float(), log_w.float(), k)
    assert got32.item() == pytest.approx(got.item(), abs=1e-5)


def test_kl_reuses_neighbors():
    x = torch.randn(40, 3, generator=gen(4), dtype=torch.float64)
    nbrs = knn_indices(x, 6)
    for step in range(3):
        log_w = torch.randn(40, generator=gen(step), dtype=torch.float64)
        a = knn_kl_divergence(None, log_w, neighbors=nbrs)
        b = knn_kl_divergence(x, log_w, 6, nbrs)
        c = knn_kl_divergence(x, log_w, 6)
        assert a.item() == b.item() == c.item()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("lengths", [[10, 10, 10], [1, 7, 23, 4], [50]])
@pytest.mark.parametrize("value", [0.0, -1234.5, 3000.0])
def test_kl_exactly_zero_for_equal_weights(dtype, lengths, value):
    lengths_t = torch.tensor(lengths)
    n = int(lengths_t.sum())
    x = torch.randn(n, 3, generator=gen(n), dtype=dtype)
    traj_log_w = torch.full((len(lengths),), value, dtype=dtype)
    log_w = traj_log_w.repeat_interleave(lengths_t)
    for k in {1, min(5, n), n}:
        assert knn_kl_divergence(x, log_w, k).item() == 0.0


def test_kl_gradient_gradcheck_float64():
    x = torch.randn(25, 2, generator=gen(5), dtype=torch.float64)
    nbrs = knn_indices(x, 4)
    log_w = torch.randn(25, generator=gen(6), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda lw: knn_kl_divergence(None, lw, neighbors=nbrs), (log_w,)
    )
    loss = knn_kl_divergence(None, log_w, neighbors=nbrs)
    (grad,) = torch.autograd.grad(loss, log_w)
    assert torch.isfinite(grad).all()
    # shift invariance: the gradient sums to zero
    assert grad.sum().item() == pytest.approx(0.0, abs=1e-12)


def test_kl_gradient_through_trajectory_weights():
    lengths = torch.tensor([5, 12, 8])
    x = torch.randn(int(lengths.sum()), 2, generator=gen(7), dtype=torch.float64)
    nbrs = knn_indices(x, 3)
    target = torch.randn(3, 3, generator=gen(8), dtype=torch.float64, requires_grad=True)
    behavior = torch.randn(3, 3, generator=gen(9), dtype=torch.float64)

    def loss(t):
        lam = trajectory_log_weights(t, behavior).repeat_interleave(lengths)
        return knn_kl_divergence(None, lam, neighbors=nbrs)

    assert torch.autograd.gradcheck(loss, (target,))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kl_finite_for_hopper_scale_log_likelihoods(dtype):
    # 4 behavior / 4 target policies, 6 trajectories of up to 1,000 steps:
    # per-trajectory log-likelihoods in the thousands, differing by hundreds.
    lengths = torch.tensor([1000, 400, 1000, 20, 700, 1000])
    behavior = -3000.0 + 300 * torch.randn(4, 6, generator=gen(10), dtype=dtype)
    target = (-3000.0 + 300 * torch.randn(4, 6, generator=gen(11), dtype=dtype)).requires_grad_()
    lam = trajectory_log_weights(target, behavior)
    assert torch.isfinite(lam).all() and lam.abs().max() > 100  # exp() would overflow/underflow
    x = torch.randn(int(lengths.sum()), 11, generator=gen(12), dtype=dtype)
    loss = knn_kl_divergence(x, lam.repeat_interleave(lengths), 10)
    assert torch.isfinite(loss)
    loss.backward()
    assert torch.isfinite(target.grad).all()
    ess = effective_sample_size(lam)
    assert torch.isfinite(ess) and 1.0 - 1e-5 <= ess.item() <= 6.0 + 1e-5


def test_kl_zero_when_neighborhoods_cover_everything():
    # k = N: every neighborhood holds all the mass, whatever the weights
    x = torch.randn(30, 2, generator=gen(13), dtype=torch.float64)
    log_w = torch.full((30,), -1e4, dtype=torch.float64)
    log_w[0] = 0.0
    nbrs = knn_indices(x, 30)  # every neighborhood is everything
    assert knn_kl_divergence(None, log_w, neighbors=nbrs).item() == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(
    "args,kwargs,exc,match",
    [
        ((torch.zeros(4, 2), [0.0] * 4, 2), {}, TypeError, "log_weights"),
        ((torch.zeros(4, 2), torch.zeros(4, 1), 2), {}, ValueError, "log_weights"),
        ((torch.zeros(4, 2), torch.zeros(5), 2), {}, ValueError, "particles"),
        ((None, torch.zeros(4), 2), {}, ValueError, "particles"),
        ((torch.zeros(4, 2), torch.zeros(4)), {}, ValueError, "k"),
        ((None, torch.zeros(4)), {"neighbors": [[0]] * 4}, TypeError, "neighbors"),
        (
            (None, torch.zeros(4)),
            {"neighbors": torch.zeros(3, 2, dtype=torch.int64)},
            ValueError,
            "neighbors",
        ),
        ((None, torch.zeros(4)), {"neighbors": torch.zeros(4, 2)}, ValueError, "neighbors"),
        (
            (None, torch.zeros(4), 3),
            {"neighbors": torch.zeros(4, 2, dtype=torch.int64)},
            ValueError,
            "neighbors",
        ),
        (
            (None, torch.zeros(4)),
            {"neighbors": torch.full((4, 2), 4, dtype=torch.int64)},
            ValueError,
            "neighbors",
        ),
    ],
)
def test_kl_bad_input(args, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        knn_kl_divergence(*args, **kwargs)


# ---------------------------------------------------------------- trajectory_log_weights


@pytest.mark.parametrize("p_target,p_behavior,n", [(3, 3, 5), (1, 4, 7), (6, 2, 1)])
def test_trajectory_log_weights_match_direct(p_target, p_behavior, n):
    target = torch.randn(p_target, n, generator=gen(p_target), dtype=torch.float64) * 10 - 20
    behavior = (
        torch.randn(p_behavior, n, generator=gen(p_behavior + 50), dtype=torch.float64) * 10 - 20
    )
    got = trajectory_log_weights(target, behavior)
    assert got.shape == (n,) and got.dtype == torch.float64
    np.testing.assert_allclose(
        got.numpy(), reference_log_weights(target.numpy(), behavior.numpy()), rtol=1e-12, atol=1e-12
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_trajectory_log_weights_huge_values(dtype):
    target = torch.tensor([[-5000.0, -1e5, 8000.0], [-5002.0, -1.1e5, 7990.0]], dtype=dtype)
    behavior = torch.tensor([[-5001.0, -1e5, 8000.0], [-5003.0, -1e5, 8010.0]], dtype=dtype)
    got = trajectory_log_weights(target, behavior)
    assert torch.isfinite(got).all()
    # shifts cancel: lambda_j equals the direct formula on values offset by the column max
    shift_t = target.double() - target.double().amax(0)
    shift_b = behavior.double() - behavior.double().amax(0)
    expected = reference_log_weights(shift_t.numpy(), shift_b.numpy())
    expected += (target.double().amax(0) - behavior.double().amax(0)).numpy()
    # up to rounding of the inputs' magnitude (1e5) in dtype
    atol = 8 * torch.finfo(dtype).eps * 1.1e5
    np.testing.assert_allclose(got.double().numpy(), expected, rtol=0, atol=atol)


@pytest.mark.parametrize(
    "target,behavior,exc,match",
    [
        ([[0.0]], torch.zeros(1, 1), TypeError, "log_prob_target"),
        (torch.zeros(1, 1), [[0.0]], TypeError, "log_prob_behavior"),
        (torch.zeros(3), torch.zeros(1, 3), ValueError, "log_prob_target"),
        (torch.zeros(1, 3), torch.zeros(1, 3, dtype=torch.int64), ValueError, "log_prob_behavior"),
        (torch.zeros(0, 3), torch.zeros(1, 3), ValueError, "log_prob_target"),
        (torch.zeros(2, 3), torch.zeros(2, 4), ValueError, "same number of trajectories"),
        (torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.float64), ValueError, "dtype"),
    ],
)
def test_trajectory_log_weights_bad_input(target, behavior, exc, match):
    with pytest.raises(exc, match=match):
        trajectory_log_weights(target, behavior)


# ---------------------------------------------------------------- effective_sample_size


@pytest.mark.parametrize("n", [1, 7, 1000])
def test_ess_equal_weights(n):
    for value in (0.0, -3000.0, 5000.0):
        ess = effective_sample_size(torch.full((n,), value, dtype=torch.float64))
        assert ess.item() == pytest.approx(n, rel=1e-12)


def test_ess_dominant_weight_and_batch():
    log_w = torch.tensor([[0.0, -800.0, -900.0, -1000.0], [0.0, 0.0, 0.0, 0.0]])
    ess = effective_sample_size(log_w)
    assert ess.shape == (2,)
    assert ess[0].item() == pytest.approx(1.0) and ess[1].item() == pytest.approx(4.0)


def test_ess_matches_direct():
    log_w = torch.randn(20, generator=gen(14), dtype=torch.float64)
    w = torch.softmax(log_w, 0)
    assert effective_sample_size(log_w).item() == pytest.approx(1 / (w**2).sum().item(), rel=1e-12)


def test_ess_bad_input():
    with pytest.raises(TypeError, match="log_weights"):
        effective_sample_size([0.0])
    with pytest.raises(ValueError, match="log_weights"):
        effective_sample_size(torch.zeros(()))
    with pytest.raises(ValueError, match="log_weights"):
        effective_sample_size(torch.zeros(3, 0))


def _gaussian_kl(mean_p, std_p, mean_q, std_q) -> float:
    """Closed-form KL between diagonal Gaussians."""
    var_p, var_q = std_p**2, std_q**2
    return float(
        0.5 * (var_p / var_q + (mean_q - mean_p) ** 2 / var_q - 1 + torch.log(var_q / var_p)).sum()
    )


@pytest.mark.parametrize(
    "dim, num_p, num_q, k, tol",
    [(1, 20_000, 20_000, 1, 0.03), (2, 10_000, 5_000, 3, 0.05), (5, 20_000, 20_000, 5, 0.1)],
)
def test_two_sample_knn_kl_matches_gaussian_closed_form(dim, num_p, num_q, k, tol) -> None:
    gen = torch.Generator().manual_seed(dim)
    mean_p, std_p = torch.zeros(dim), torch.ones(dim)
    mean_q = torch.linspace(0.2, 0.8, dim)
    std_q = torch.linspace(0.8, 1.4, dim)
    p = mean_p + std_p * torch.randn(num_p, dim, generator=gen, dtype=torch.float64)
    q = mean_q + std_q * torch.randn(num_q, dim, generator=gen, dtype=torch.float64)
    expected = _gaussian_kl(mean_p, std_p, mean_q, std_q)
    assert two_sample_knn_kl_divergence(p, q, k).item() == pytest.approx(expected, abs=tol)
    same = std_p * torch.randn(num_q, dim, generator=gen, dtype=torch.float64)
    assert abs(two_sample_knn_kl_divergence(p, same, k).item()) < tol


def test_two_sample_knn_kl_bad_input() -> None:
    x = torch.randn(10, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="distance 0"):
        two_sample_knn_kl_divergence(torch.cat([x, x[:1]]), x + 1.0)
    with pytest.raises(ValueError, match="distance 0"):
        two_sample_knn_kl_divergence(x, x.clone())
    with pytest.raises(ValueError, match="dimension"):
        two_sample_knn_kl_divergence(x, torch.randn(10, 3))
    with pytest.raises(ValueError, match="finite"):
        two_sample_knn_kl_divergence(x, torch.full((10, 2), float("nan")))
    with pytest.raises(ValueError, match="k must be"):
        two_sample_knn_kl_divergence(x, x + 1.0, k=10)
    with pytest.raises(TypeError, match="samples_q"):
        two_sample_knn_kl_divergence(x, x.numpy())


def test_unnormalized_estimator_is_not_shift_invariant() -> None:
    gen = torch.Generator().manual_seed(0)
    states = torch.randn(40, 2, generator=gen)
    nbrs = knn_indices(states, 5)
    zero = torch.zeros(40)
    assert knn_kl_divergence(None, zero, neighbors=nbrs, self_normalized=False).item() == 0.0
    shifted = torch.full((40,), -3.0)  # every ratio e^-3: the target lies elsewhere
    assert knn_kl_divergence(None, shifted, neighbors=nbrs).item() == 0.0  # eq. 1 cannot see it
    unnormalized = knn_kl_divergence(None, shifted, neighbors=nbrs, self_normalized=False)
    assert unnormalized.item() == pytest.approx(3.0)
    lam = torch.randn(40, generator=gen)  # ln(k/N / sum w) with w_j = e^lam_j / N
    expected = (math.log(5) - torch.logsumexp(lam[nbrs], dim=1)).mean()
    torch.testing.assert_close(
        knn_kl_divergence(None, lam, neighbors=nbrs, self_normalized=False), expected
    )


def reference_weighted_kl(x, log_w, v, k, self_normalized) -> float:
    """The weighted estimator literally: sum_i vbar_i ln(sum_N v_j / sum_N v_j w_j), a loop."""
    vbar = [vi / sum(v) for vi in v]
    w = [math.exp(lw) for lw in log_w]
    if self_normalized:
        norm = sum(vb * wj for vb, wj in zip(vbar, w, strict=True))
        w = [wj / norm for wj in w]
    nbrs = brute_knn(x, k)
    return sum(
        vbar[i] * math.log(sum(v[j] for j in nbrs[i]) / sum(v[j] * w[j] for j in nbrs[i]))
        for i in range(len(x))
    )


@pytest.mark.parametrize("self_normalized", [True, False])
@pytest.mark.parametrize("seed,n,d,k", [(0, 20, 2, 3), (1, 35, 4, 1), (2, 50, 3, 10)])
def test_weighted_kl_matches_reference(seed, n, d, k, self_normalized):
    x = torch.randn(n, d, generator=gen(seed), dtype=torch.float64)
    log_w = torch.randn(n, generator=gen(seed + 100), dtype=torch.float64)
    v = torch.rand(n, generator=gen(seed + 200), dtype=torch.float64) + 0.1
    got = knn_kl_divergence(x, log_w, k, particle_weights=v, self_normalized=self_normalized)
    expected = reference_weighted_kl(x.numpy(), log_w.tolist(), v.tolist(), k, self_normalized)
    assert got.item() == pytest.approx(expected, rel=1e-10, abs=1e-12)
    # equal particle weights are the unweighted estimator
    equal = knn_kl_divergence(
        x, log_w, k, particle_weights=torch.full_like(v, 3.0), self_normalized=self_normalized
    )
    plain = knn_kl_divergence(x, log_w, k, self_normalized=self_normalized)
    assert equal.item() == pytest.approx(plain.item(), rel=1e-10, abs=1e-12)
    # exactly 0 at equal log weights (zero ones without self-normalization), any v
    flat = torch.zeros(n, dtype=torch.float64) - (1234.5 if self_normalized else 0.0)
    assert knn_kl_divergence(x, flat, k, particle_weights=v, self_normalized=self_normalized) == 0


def test_weighted_kl_estimates_gaussian_kl_from_reweighted_samples():
    """Samples of N(0, 1) weighted by N(0.5, 1)/N(0, 1) represent f = N(0.5, 1).

    With the exact ratios w = N(0, 1)/N(0.5, 1) to f' = N(0, 1), KL(f || f') = 0.5^2 / 2.
    """
    x = torch.randn(20_000, 1, generator=gen(7), dtype=torch.float64)
    v = torch.exp(0.5 * x[:, 0] - 0.125)  # N(x; 0.5, 1) / N(x; 0, 1)
    log_w = -(0.5 * x[:, 0] - 0.125)
    got = knn_kl_divergence(x, log_w, 50, particle_weights=v, self_normalized=False)
    assert got.item() == pytest.approx(0.125, abs=0.02)


def test_weighted_kl_refuses_bad_weights():
    x = torch.randn(10, 2, generator=gen(0), dtype=torch.float64)
    log_w = torch.zeros(10, dtype=torch.float64)
    for bad in (torch.zeros(10), torch.ones(9), torch.full((10,), float("nan")), -torch.ones(10)):
        with pytest.raises(ValueError, match="particle_weights"):
            knn_kl_divergence(x, log_w, 3, particle_weights=bad)
    with pytest.raises(TypeError, match="particle_weights"):
        knn_kl_divergence(x, log_w, 3, particle_weights=[1.0] * 10)
