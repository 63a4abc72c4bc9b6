import math

import numpy as np
import pytest
import torch
from sklearn.mixture import GaussianMixture
from tensordict import TensorDict
from threadpoolctl import threadpool_limits

from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import (
    CuratedDataset,
    action_novelty,
    fit_gmms,
    gmm_log_prob,
    gmm_sample,
    knn_novelty,
    occupancy_uniqueness,
    sample_states,
    select_top,
    uniqueness_from_gmms,
)
from torchrl_opc.data import MASK_KEY
from torchrl_opc.modules import PolicyPopulation, PolicySpec

BACKENDS = ["torch", "sklearn"]


@pytest.fixture(autouse=True)
def one_thread():
    # these tests are small: more threads only add synchronisation (50x slower on a busy machine)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


COVARIANCES = ["full", "diag"]


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def gaussian_gmms(means, covs):
    """One single-component mixture per row: means [M, d], covariances [M, d, d]."""
    chol = torch.linalg.cholesky(covs.double())
    eye = torch.eye(means.shape[-1], dtype=torch.float64).expand_as(chol)
    prec = torch.linalg.solve_triangular(chol, eye, upper=False).mT
    return TensorDict(
        {
            "weights": torch.ones(len(means), 1, dtype=torch.float64),
            "means": means.double().unsqueeze(1),
            "precisions_cholesky": prec.unsqueeze(1),
        },
        batch_size=[len(means)],
    )


def pooled(gmms, members=None):
    """The uniform mixture of ``gmms[members]`` as one mixture of all their components."""
    sub = gmms if members is None else gmms[members]
    m, k = sub["weights"].shape
    return TensorDict(
        {
            "weights": (sub["weights"] / m).reshape(1, m * k),
            "means": sub["means"].reshape(1, m * k, -1),
            "precisions_cholesky": sub["precisions_cholesky"].flatten(0, 1).unsqueeze(0),
        },
        batch_size=[1],
    )


def gaussian_entropy(covs):
    d = covs.shape[-1]
    return 0.5 * (d * math.log(2 * math.pi * math.e) + torch.logdet(covs.double()))


def random_covs(m, d, seed=0):
    a = torch.randn(m, d, d, generator=gen(seed), dtype=torch.float64)
    return a @ a.mT / d + 0.1 * torch.eye(d, dtype=torch.float64)


def trajectories(obs, mask=None):
    if mask is None:
        mask = torch.ones(obs.shape[:3], dtype=torch.bool)
    return TensorDict({"observation": obs, MASK_KEY: mask}, batch_size=obs.shape[:3])


def hopper_like(num_policies=12, seed=0):
    """Random walks in 11-d with Hopper-like episode lengths and the degenerate cases."""
    g = gen(seed)
    n, steps, d = 3, 40, 11
    scale = torch.exp(torch.randn(num_policies, 1, 1, 1, generator=g) - 2)
    obs = 1.0 + torch.randn(num_policies, n, steps, d, generator=g).mul(scale).cumsum(2)
    lengths = torch.randint(3, steps, (num_policies, n), generator=g)
    lengths[0] = 3  # falls after 3 steps every time
    lengths[1] = torch.tensor([1, 0, 0])  # a single state: fewer than the components
    lengths[2] = steps
    obs[2] = 0.5  # all states identical
    lengths[3] = torch.tensor([2, 0, 0])  # two states
    mask = torch.arange(steps) < lengths.unsqueeze(-1)
    return trajectories(obs, mask)


# ----------------------------------------------------------------------------- GMMs


@pytest.mark.parametrize("covariance_type", COVARIANCES)
def test_log_prob_equals_sklearn_for_the_same_parameters(covariance_type):
    x = torch.randn(300, 4, generator=gen(), dtype=torch.float64).cumsum(0)
    with threadpool_limits(1):  # OpenMP k-means on a busy 2-core machine can take minutes
        gm = GaussianMixture(3, covariance_type=covariance_type, random_state=0).fit(x.numpy())
    gmms = TensorDict(
        {
            "weights": torch.from_numpy(gm.weights_)[None],
            "means": torch.from_numpy(gm.means_)[None],
            "precisions_cholesky": torch.from_numpy(gm.precisions_cholesky_)[None],
        },
        batch_size=[1],
    )
    ours = gmm_log_prob(gmms, x[None])[0]
    torch.testing.assert_close(
        ours, torch.from_numpy(gm.score_samples(x.numpy())), atol=1e-10, rtol=0
    )


@pytest.mark.parametrize("covariance_type", COVARIANCES)
def test_torch_em_matches_sklearn_log_likelihood(covariance_type):
    # separated clusters: both reach the same optimum, log-likelihood per point within 1e-3
    g = gen(1)
    m, length, d = 10, 300, 5
    centers = torch.randn(m, 3, d, generator=g) * 10
    labels = torch.randint(3, (m, length), generator=g)
    spread = torch.rand(m, 1, 1, generator=g) + 0.1
    x = centers.gather(1, labels[..., None].expand(-1, -1, d))
    x = x + spread * torch.randn(m, length, d, generator=g)
    kwargs = {"covariance_type": covariance_type}
    ll_torch = gmm_log_prob(fit_gmms(x, **kwargs), x.double()).mean(1)
    ll_sklearn = gmm_log_prob(fit_gmms(x, backend="sklearn", **kwargs), x.double()).mean(1)
    assert (ll_torch - ll_sklearn).abs().max() < 1e-3
    # random walks (no clear optimum, local optima differ): equally good on average
    walks = torch.randn(40, 4, 40, 11, generator=g).cumsum(2) * 0.1
    flat = walks.flatten(1, 2).double()
    diff = gmm_log_prob(fit_gmms(walks, **kwargs), flat).mean(1) - gmm_log_prob(
        fit_gmms(walks, backend="sklearn", **kwargs), flat
    ).mean(1)
    assert diff.mean().abs() < 0.2


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("covariance_type", COVARIANCES)
def test_fit_degenerate_states_gives_finite_mixtures(backend, covariance_type):
    td = hopper_like()
    gmms = fit_gmms(
        td["observation"], td[MASK_KEY], backend=backend, covariance_type=covariance_type
    )
    for value in gmms.values():
        assert torch.isfinite(value).all()
    torch.testing.assert_close(gmms["weights"].sum(-1), torch.ones(12, dtype=torch.float64))
    points = td["observation"].flatten(1, 2).double()
    assert torch.isfinite(gmm_log_prob(gmms, points)).all()
    # one state: a spike at it with the reg_covar covariance, H = d/2 log(2 pi e 1e-6)
    one = uniqueness_from_gmms(gmms[1:2], reference=None, num_particles=64)
    assert one["entropy"].item() == pytest.approx(
        5.5 * math.log(2 * math.pi * math.e * 1e-6), abs=0.5
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_fit_is_seeded(backend):
    td = hopper_like()
    a = fit_gmms(td["observation"], td[MASK_KEY], backend=backend, seed=3)
    b = fit_gmms(td["observation"], td[MASK_KEY], backend=backend, seed=3)
    assert (a == b).all()


def test_fit_rejects_bad_input():
    x = torch.randn(3, 10, 2)
    with pytest.raises(TypeError, match="states"):
        fit_gmms(x.numpy())
    with pytest.raises(ValueError, match="states"):
        fit_gmms(torch.randn(10, 2))
    with pytest.raises(ValueError, match="mask"):
        fit_gmms(x, torch.ones(3, 10))
    with pytest.raises(ValueError, match="mask has no valid state for policies \\[1\\]"):
        fit_gmms(x, torch.arange(10).expand(3, 10) < torch.tensor([[5], [0], [5]]))
    with pytest.raises(ValueError, match="finite"):
        fit_gmms(torch.full((3, 10, 2), math.nan))
    with pytest.raises(ValueError, match="backend"):
        fit_gmms(x, backend="jax")
    with pytest.raises(ValueError, match="covariance_type"):
        fit_gmms(x, covariance_type="tied")
    with pytest.raises(ValueError, match="num_components"):
        fit_gmms(x, num_components=0)
    with pytest.raises(ValueError, match="reg_covar"):
        fit_gmms(x, reg_covar=-1.0)
    with pytest.raises(ValueError, match="seed must be an int"):
        fit_gmms(x, seed=1.5)


@pytest.mark.parametrize("covariance_type", COVARIANCES)
def test_samples_follow_the_mixture(covariance_type):
    g = gen(2)
    cov = random_covs(1, 3)[0]
    if covariance_type == "diag":
        cov = torch.diag(cov.diagonal())
    # seeded draw from N(mean, cov): the global RNG made this test depend on test order
    noise = torch.randn(1, 4000, 3, generator=gen(3), dtype=torch.float64)
    mean = torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
    states = (mean + noise @ torch.linalg.cholesky(cov).mT).float()
    gmms = fit_gmms(states, num_components=1, covariance_type=covariance_type)
    samples = gmm_sample(gmms, 20_000, generator=g)[0]
    torch.testing.assert_close(samples.mean(0), states[0].double().mean(0), atol=0.05, rtol=0)
    torch.testing.assert_close(samples.T.cov(), states[0].double().T.cov(), atol=0.08, rtol=0)
    # stratified component counts: floor or ceil of N * w_k
    two = TensorDict(
        {
            "weights": torch.tensor([[0.3, 0.7]], dtype=torch.float64),
            "means": torch.tensor([[[-100.0], [100.0]]], dtype=torch.float64),
            "precisions_cholesky": torch.ones(1, 2, 1, dtype=torch.float64),
        },
        batch_size=[1],
    )
    for seed in range(5):
        assert (gmm_sample(two, 10, generator=gen(seed)) < 0).sum() == 3


# ------------------------------------------------------------------------ uniqueness


def test_entropy_of_gaussian_occupancies_is_analytic():
    m, d = 4, 3
    means = torch.randn(m, d, generator=gen(), dtype=torch.float64) * 3
    covs = (
        random_covs(m, d) * torch.tensor([0.1, 1.0, 5.0, 20.0], dtype=torch.float64)[:, None, None]
    )
    out = uniqueness_from_gmms(
        gaussian_gmms(means, covs), reference=None, num_particles=16, entropy_particles=20_000
    )
    # MC standard error sqrt(d / 2 / N) = 0.009
    torch.testing.assert_close(out["entropy"], gaussian_entropy(covs), atol=0.04, rtol=0)
    # the same through fitted mixtures on states drawn from those Gaussians
    states = (
        torch.distributions.MultivariateNormal(means, covs).sample((2, 2000)).permute(2, 0, 1, 3)
    )
    fitted = occupancy_uniqueness(
        trajectories(states.float()), reference=None, num_particles=16, entropy_particles=4000
    )
    torch.testing.assert_close(fitted["entropy"], gaussian_entropy(covs), atol=0.1, rtol=0)


def test_mean_score_is_the_mixture_entropy():
    # App. B.1: H(d_Psi) = mean_i rho_i when the reference is the whole population
    m, d = 5, 2
    means = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.5], [4.0, 4.0], [0.5, 0.5]])
    gmms = gaussian_gmms(means, random_covs(m, d, seed=1))
    out = uniqueness_from_gmms(gmms, reference=None, num_particles=20_000, entropy_particles=20_000)
    mixture = pooled(gmms)
    particles = gmm_sample(mixture, 200_000, generator=gen(9))
    true_entropy = -gmm_log_prob(mixture, particles).mean()
    assert out["score"].mean().item() == pytest.approx(true_entropy.item(), abs=0.02)
    torch.testing.assert_close(out["entropy"] + out["kl"], out["score"], rtol=0, atol=1e-12)
    # and the direct MC estimate of each KL against the pooled mixture
    for i in range(m):
        x = gmm_sample(gmms[i : i + 1], 20_000, generator=gen(i))
        kl = (gmm_log_prob(gmms[i : i + 1], x) - gmm_log_prob(mixture, x)).mean()
        assert out["kl"][i].item() == pytest.approx(kl.item(), abs=0.03)


def test_kl_limits_identical_and_separated_policies():
    d = 2
    same = gaussian_gmms(torch.zeros(6, d), random_covs(1, d).expand(6, d, d))
    out = uniqueness_from_gmms(same, reference=None, num_particles=500)
    torch.testing.assert_close(out["kl"], torch.zeros(6, dtype=torch.float64), atol=1e-9, rtol=0)
    far = gaussian_gmms(torch.arange(6.0)[:, None].expand(6, d) * 1e3, random_covs(6, d))
    out = uniqueness_from_gmms(far, reference=None, num_particles=500)
    torch.testing.assert_close(
        out["kl"], torch.full((6,), math.log(6), dtype=torch.float64), atol=1e-9, rtol=0
    )


def test_kl_is_bounded_by_the_reference_size():
    td = hopper_like(30, seed=4)
    gmms = fit_gmms(td["observation"], td[MASK_KEY])
    out = uniqueness_from_gmms(gmms, reference=8, num_particles=128)
    member = out["in_reference"]
    assert member.sum() == 8
    assert (out["kl"][member] <= math.log(8) + 1e-9).all()
    assert (out["kl"][~member] <= math.log(9) + 1e-9).all()
    assert (out["kl"] >= -0.05).all()  # a Monte Carlo estimate of a KL: >= 0 up to noise
    for value in out.values():
        assert torch.isfinite(value.double()).all()
    # without include_self, a far policy outside the reference is not bounded
    far = gaussian_gmms(torch.tensor([[0.0], [0.1], [50.0]]), torch.ones(3, 1, 1))
    ref = torch.tensor([0, 1])
    bounded = uniqueness_from_gmms(far, reference=ref, num_particles=64)
    unbounded = uniqueness_from_gmms(far, reference=ref, num_particles=64, include_self=False)
    assert bounded["kl"][2] <= math.log(3) + 1e-9
    assert unbounded["kl"][2] > 100
    torch.testing.assert_close(bounded["kl"][:2], unbounded["kl"][:2], rtol=0, atol=0)


def test_reference_subset_matches_a_direct_computation():
    gmms = fit_gmms(hopper_like(10)["observation"])
    ref = torch.tensor([1, 4, 7])
    out = uniqueness_from_gmms(gmms, reference=ref, num_particles=256, seed=5)
    assert out["in_reference"].nonzero().flatten().tolist() == [1, 4, 7]
    # the same numbers from the particles of the same seed, against the pooled mixture
    again = uniqueness_from_gmms(gmms, reference=ref, num_particles=256, seed=5)
    assert (out == again).all()
    for i in (0, 4):
        members = ref if i in ref else torch.cat([ref, torch.tensor([i])])
        mixture = pooled(gmms, members)
        x = gmm_sample(gmms[i : i + 1], 20_000, generator=gen(i))
        score = -gmm_log_prob(mixture.expand(1), x).mean()
        assert out["score"][i].item() == pytest.approx(score.item(), abs=0.3)


@pytest.mark.parametrize("population", ["hopper_like", "overlapping_gaussians"])
def test_sum_form_has_lower_variance_than_cross_entropy_form(population):
    # the same number of particles evaluated under the (costly) reference mixture
    if population == "hopper_like":
        gmms = fit_gmms(hopper_like(6, seed=2)["observation"])
    else:
        means = torch.randn(6, 3, generator=gen(3), dtype=torch.float64)
        gmms = gaussian_gmms(means, random_covs(6, 3))
    mixture = pooled(gmms).expand(6)
    ours, cross_entropy = [], []
    for seed in range(30):
        ours.append(
            uniqueness_from_gmms(gmms, reference=None, num_particles=64, seed=seed)["score"]
        )
        x = gmm_sample(gmms, 64, generator=gen(100 + seed))
        cross_entropy.append(-gmm_log_prob(mixture, x).mean(1))
    ours, cross_entropy = torch.stack(ours), torch.stack(cross_entropy)
    # both estimate the same rho
    assert (ours.mean(0) - cross_entropy.mean(0)).abs().max() < 0.15
    # a policy far from the others: KL's log-ratio is ~constant, far less variance
    margin = 0.5 if population == "hopper_like" else 0.9
    assert ours.std(0).mean() < margin * cross_entropy.std(0).mean()


@pytest.mark.parametrize("backend", BACKENDS)
def test_degenerate_trajectories_score_finite(backend):
    out = occupancy_uniqueness(hopper_like(), backend=backend, reference=6, num_particles=64)
    assert out.batch_size == (12,)
    for key in ("entropy", "kl", "score"):
        assert torch.isfinite(out[key]).all()
    # the spikes (one state, identical states) have the lowest entropies
    assert set(out["entropy"].argsort()[:2].tolist()) == {1, 2}


def test_backends_agree_on_a_population():
    g = gen(6)
    centers = torch.randn(8, 1, 1, 3, generator=g) * 5
    spread = torch.linspace(0.1, 2.0, 8).view(8, 1, 1, 1)
    td = trajectories(centers + spread * torch.randn(8, 2, 100, 3, generator=g))
    kwargs = {"reference": None, "num_particles": 2000, "num_components": 2}
    a = occupancy_uniqueness(td, backend="torch", **kwargs)["score"]
    b = occupancy_uniqueness(td, backend="sklearn", **kwargs)["score"]
    torch.testing.assert_close(a, b, atol=0.15, rtol=0)


def test_scores_are_seeded_and_strided():
    td = hopper_like()
    a = occupancy_uniqueness(td, reference=5, num_particles=32, seed=1)
    b = occupancy_uniqueness(td, reference=5, num_particles=32, seed=1)
    c = occupancy_uniqueness(td, reference=5, num_particles=32, seed=2)
    assert (a == b).all()
    assert not torch.equal(a["score"], c["score"])
    strided = occupancy_uniqueness(td, stride=2, reference=5, num_particles=32)
    assert torch.isfinite(strided["score"]).all()


def test_uniqueness_rejects_bad_input():
    td = hopper_like()
    with pytest.raises(TypeError, match="trajectories"):
        occupancy_uniqueness(td["observation"])
    with pytest.raises(ValueError, match="observation_key"):
        occupancy_uniqueness(td, observation_key="obs")
    with pytest.raises(ValueError, match="mask"):
        occupancy_uniqueness(
            td.exclude(MASK_KEY).set(MASK_KEY, td[MASK_KEY][..., None].expand(12, 3, 40, 2))
        )
    with pytest.raises(ValueError, match="stride"):
        occupancy_uniqueness(td, stride=0)
    gmms = fit_gmms(td["observation"], td[MASK_KEY])
    for bad in (0, -3, 2.5, True, torch.tensor([0, 0]), torch.tensor([20]), torch.tensor([0.5])):
        with pytest.raises(ValueError, match="reference"):
            uniqueness_from_gmms(gmms, reference=bad)
    with pytest.raises(ValueError, match="num_particles"):
        uniqueness_from_gmms(gmms, num_particles=0)
    with pytest.raises(TypeError, match="include_self"):
        uniqueness_from_gmms(gmms, include_self=1)
    with pytest.raises(ValueError, match="precisions_cholesky"):
        uniqueness_from_gmms(gmms.exclude("precisions_cholesky"))
    with pytest.raises(TypeError, match="gmms"):
        uniqueness_from_gmms({"weights": 1})


# --------------------------------------------------------------------------- novelty


def small_population(num=12, env_name="reacher", seed=0):
    return PolicyPopulation.uniform(PolicySpec.for_env(env_name), num, generator=gen(seed))


@pytest.mark.parametrize("metric,p", [("euclidean", 2), ("manhattan", 1)])
def test_action_novelty_matches_a_direct_computation(metric, p):
    pop = small_population()
    states = torch.rand(5, 6, generator=gen(1)) * 2 - 1
    k = 3
    scores = action_novelty(pop, states, k=k, metric=metric, batch_size=5)
    actions = [pop.to_module(i)(states)[0].detach().flatten().double() for i in range(len(pop))]
    for i in range(len(pop)):
        dist = sorted(
            torch.linalg.vector_norm(actions[i] - actions[j], ord=p).item()
            for j in range(len(pop))
            if j != i
        )
        assert scores[i].item() == pytest.approx(np.mean(dist[:k]), rel=1e-5)


def test_knn_novelty_counts_duplicates_but_not_self():
    features = torch.tensor([[0.0], [0.0], [2.0], [5.0]])
    torch.testing.assert_close(
        knn_novelty(features, k=1), torch.tensor([0.0, 0.0, 2.0, 3.0], dtype=torch.float64)
    )
    torch.testing.assert_close(
        knn_novelty(features, k=2), torch.tensor([1.0, 1.0, 2.0, 4.0], dtype=torch.float64)
    )


def test_novelty_rejects_bad_input():
    pop = small_population(5)
    states = torch.zeros(3, 6)
    with pytest.raises(ValueError, match="k must be smaller"):
        action_novelty(pop, states, k=5)
    with pytest.raises(ValueError, match="k must be a positive int"):
        action_novelty(pop, states, k=0)
    with pytest.raises(ValueError, match="metric"):
        action_novelty(pop, states, k=2, metric="kl")
    with pytest.raises(ValueError, match="states"):
        action_novelty(pop, torch.zeros(3, 4), k=2)
    with pytest.raises(TypeError, match="population"):
        action_novelty(pop.params, states, k=2)
    with pytest.raises(ValueError, match="features"):
        knn_novelty(torch.tensor([[math.inf], [0.0]]), k=1)


def test_sample_states_draws_valid_steps_without_replacement():
    td = hopper_like(20)
    obs, mask = td["observation"], td[MASK_KEY]
    for num in (5, 50):  # the rejection path, then the exact one (valid steps <= 4 * num)
        states = sample_states(td, num, seed=3)
        assert torch.equal(states, sample_states(td, num, seed=3))
        own_key = td.clone().rename_key_(MASK_KEY, "valid")  # a user's own mask key
        assert torch.equal(states, sample_states(own_key, num, seed=3, mask_key="valid"))
        valid = obs[mask]
        assert states.shape == (min(num, len(valid)), 11)
        hits = (states[:, None] == valid[None]).all(-1)
        assert hits.any(1).all()
    sparse = torch.zeros(4, 1, 1000, dtype=torch.bool)
    sparse[:, :, :2] = True
    few = trajectories(torch.arange(4000.0).view(4, 1, 1000, 1), sparse)
    picked = sample_states(few, 6, seed=0).flatten()
    assert len(picked.unique()) == 6 and (picked % 1000 < 2).all()
    assert len(sample_states(few, 100)) == 8


# ------------------------------------------------------------------------- selection


def test_select_top_fractions_and_ties():
    scores = torch.tensor([1.0, 5.0, 3.0, 5.0, 0.0, 3.0])
    assert select_top(scores, 0.5).tolist() == [1, 3, 2]  # the tie at 3 keeps index 2
    assert select_top(scores, 1.0).tolist() == [1, 3, 2, 5, 0, 4]
    assert select_top(scores, 1e-9).tolist() == [1]  # at least one
    assert select_top(scores, 0.34).tolist() == [1, 3, 2]  # ceil(2.04)
    assert len(select_top(torch.randn(50_000, generator=gen()))) == 2500  # not 2501
    assert select_top(TensorDict({"score": scores}, [6]), 0.2).tolist() == [1, 3]
    assert select_top(torch.tensor([2, 7, 1]), 0.3).tolist() == [1]


def test_select_top_rejects_bad_input():
    scores = torch.randn(10)
    for bad in (0, 0.0, -0.1, 1.5, math.nan, math.inf):
        with pytest.raises(ValueError, match="fraction"):
            select_top(scores, bad)
    for bad in ("0.1", None, True):
        with pytest.raises(TypeError, match="fraction"):
            select_top(scores, bad)
    with pytest.raises(ValueError, match="NaN"):
        select_top(torch.tensor([1.0, math.nan]))
    with pytest.raises(ValueError, match="scores"):
        select_top(torch.randn(3, 2))
    with pytest.raises(ValueError, match="scores"):
        select_top(torch.tensor([]))
    with pytest.raises(TypeError, match="scores"):
        select_top([1.0, 2.0])
    with pytest.raises(ValueError, match="score"):
        select_top(TensorDict({"kl": scores}, [10]))


def test_curated_dataset_round_trip_and_bad_scores(tmp_path):
    spec = PolicySpec.for_env("hopper")
    pop = PolicyPopulation.uniform(spec, 30, generator=torch.Generator().manual_seed(0))
    scores = torch.linspace(0, 1, 30).flip(0)
    data = CuratedDataset.from_scores(pop, scores, select_top(scores, 0.1), name="OPC")
    assert data.policy_ids.tolist() == [0, 1, 2]
    data.save(tmp_path / "curated")
    data.save(tmp_path / "curated")  # saving over its own dataset replaces it
    loaded = CuratedDataset.load(tmp_path / "curated")
    assert torch.equal(loaded.params, pop.params[:3]) and loaded.name == "OPC"
    assert torch.equal(loaded.scores, scores[:3])
    assert [p.name for p in tmp_path.iterdir()] == ["curated"]  # no temporary left behind
    with pytest.raises(ValueError, match=r"\[30\]"):
        CuratedDataset.from_scores(pop, scores[:5], [0], name="OPC")
    with pytest.raises(ValueError, match="not a curated dataset"):
        CuratedDataset.load(tmp_path)


@pytest.mark.parametrize("backend", ["torch", "sklearn"])
def test_mixtures_fitted_in_pieces_equal_the_population_fitted_whole(backend):
    gen = torch.Generator().manual_seed(3)
    states = torch.randn(23, 40, 3, generator=gen).cumsum(1)
    mask = torch.rand(23, 40, generator=gen) < 0.8
    mask[:, 0] = True
    whole = fit_gmms(states, mask, seed=4, backend=backend)
    pieces = torch.cat(
        [
            fit_gmms(states[i : i + 5], mask[i : i + 5], seed=4, first_policy=i, backend=backend)
            for i in range(0, 23, 5)
        ]
    )
    assert (whole == pieces).all()  # bitwise: each mixture depends on its own policy only


def test_scores_do_not_depend_on_how_the_particles_are_chunked():
    gen = torch.Generator().manual_seed(5)
    gmms = fit_gmms(torch.randn(30, 50, 2, generator=gen).cumsum(1), seed=0)
    scores = [
        uniqueness_from_gmms(gmms, reference=8, num_particles=64, seed=2, chunk_rows=rows)
        for rows in (64, 640, 2**20)
    ]
    for other in scores[1:]:
        assert torch.equal(other["score"], scores[0]["score"])


def test_a_store_scored_chunk_by_chunk_equals_its_padded_trajectories(tmp_path):
    spec = PolicySpec.for_env("hopper")
    pop = PolicyPopulation.uniform(spec, 9, generator=torch.Generator().manual_seed(0))
    store = PolicyPopulationCollector(
        "hopper",
        pop,
        trajectories_per_policy=2,
        policies_per_chunk=4,
        storage_dir=tmp_path,
        progress=False,
    ).collect()
    kwargs = dict(reference=5, num_particles=32, entropy_particles=64, stride=2, seed=3)
    padded = occupancy_uniqueness(store.trajectories(["observation"]), **kwargs)
    chunked = occupancy_uniqueness(store, **kwargs)
    assert (padded == chunked).all()
    with pytest.raises(ValueError, match="executor must be"):
        occupancy_uniqueness(store, executor="dask", **kwargs)
    with pytest.raises(ValueError, match="pass the store"):
        occupancy_uniqueness(store.trajectories(["observation"]), executor="ray", **kwargs)
