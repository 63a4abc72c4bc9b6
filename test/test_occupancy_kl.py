"""Tests of the TorchRL losses :class:`OccupancyKLLoss` and :class:`ActionKLLoss`."""

from __future__ import annotations

import math
import re

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_opc.data import MASK_KEY
from torchrl_opc.modules import PolicyPopulation, PolicySpec
from torchrl_opc.modules.autoencoder import PolicyAutoencoder
from torchrl_opc.objectives import (
    ActionKLLoss,
    OccupancyKLLoss,
    knn_indices,
    knn_kl_divergence,
    trajectory_log_weights,
)

SPEC = PolicySpec(obs_low=(-1.0, -1.0, -1.0), obs_high=(1.0, 1.0, 1.0), action_dim=2, hidden=(8,))


class Identity(nn.Module):
    """A perfect "autoencoder": returns the parameters unchanged (and owns a parameter)."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, params: torch.Tensor) -> torch.Tensor:
        return params * self.scale


def make_batch(
    spec: PolicySpec = SPEC,
    num_policies: int = 3,
    num_traj: int = 2,
    horizon: int = 12,
    seed: int = 0,
    low: float = -1.0,
    high: float = 1.0,
) -> TensorDict:
    """Deterministic rollouts-like data: actions are the policies' mean actions, padded."""
    gen = torch.Generator().manual_seed(seed)
    params = torch.empty(num_policies, spec.num_params).uniform_(low, high, generator=gen)
    obs_low, obs_high = torch.tensor(spec.obs_low), torch.tensor(spec.obs_high)
    obs = obs_low + (obs_high - obs_low) * torch.rand(
        num_policies, num_traj, horizon, spec.obs_dim, generator=gen
    )
    pop = PolicyPopulation(spec, params)
    with torch.no_grad():
        action = pop.mean_action(obs.reshape(num_policies, -1, spec.obs_dim))
    action = action.reshape(num_policies, num_traj, horizon, spec.action_dim)
    lengths = torch.randint(horizon // 2, horizon + 1, (num_policies, num_traj), generator=gen)
    mask = torch.arange(horizon) < lengths[..., None]
    obs = torch.where(mask[..., None], obs, torch.full_like(obs, float("nan")))  # junk padding
    return TensorDict(
        {"params": params, "observation": obs, "action": action, MASK_KEY: mask},
        batch_size=[num_policies],
    )


def direct_occupancy_kl(
    autoencoder: nn.Module,
    spec: PolicySpec,
    td: TensorDict,
    k: int,
    action_std: str = "fixed",
    bandwidth: float = 0.1,
    particle_stride: int = 1,
    self_normalized: bool = False,
    length_normalized: bool = True,
    likelihood_stride: int = 1,
    policy_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. 1 computed trajectory by trajectory, step by step, with the functional core.

    With ``likelihood_stride``, each trajectory's log-likelihood is its sum over
    every ``likelihood_stride``-th valid step times its valid steps over those;
    with ``policy_weights``, policy ``i``'s share of the mixture is proportional to its weight.
    """
    params, obs, action, mask = td["params"], td["observation"], td["action"], td[MASK_KEY]
    recon = autoencoder(params)
    num_policies, num_traj = obs.shape[:2]

    def log_lik(policy: torch.Tensor, s: torch.Tensor, a: torch.Tensor, std_of=None):
        mean, log_std = PolicyPopulation(spec, policy[None]).distribution_params(s)
        if action_std == "fixed":
            log_std = torch.full_like(mean, math.log(bandwidth))
        elif action_std == "original":
            log_std = PolicyPopulation(spec, std_of[None]).distribution_params(s)[1]
        dist = torch.distributions.Normal(mean[0], log_std[0].exp())
        return dist.log_prob(a).double().sum()  # every valid step, summed in float64

    log_p, log_q, particles, lengths, steps = [], [], [], [], []
    for p in range(num_policies):
        for j in range(num_traj):
            s, a = obs[p, j][mask[p, j]], action[p, j][mask[p, j]]
            scored_s, scored_a = s[::likelihood_stride], a[::likelihood_stride]
            full = len(s) / len(scored_s)  # the sum over every step, estimated
            log_p.append(
                torch.stack([log_lik(params[i], scored_s, scored_a, params[i]) for i in range(3)])
                * full
            )
            log_q.append(
                torch.stack([log_lik(recon[i], scored_s, scored_a, params[i]) for i in range(3)])
                * full
            )
            particles.append(spec.normalize(s[::particle_stride]))
            lengths.append(len(particles[-1]))
            steps.append(len(s))
    scale = torch.ones(len(steps), dtype=torch.float64)
    if length_normalized:  # every trajectory's log-likelihoods tempered to the mean length
        steps = torch.tensor(steps, dtype=torch.float64)
        scale = steps.mean() / steps
    lam = trajectory_log_weights(
        torch.stack(log_q, 1).double() * scale, torch.stack(log_p, 1).detach().double() * scale
    )
    lam = lam.repeat_interleave(torch.tensor(lengths))
    particles = torch.cat(particles)
    # d_Psi, the uniform mixture of the policies' occupancies: 1/P per policy's particles
    per_policy = torch.tensor(lengths).view(num_policies, num_traj).sum(1)
    share = (1.0 / per_policy).repeat_interleave(per_policy).double()
    if policy_weights is not None:
        share = share * policy_weights.double().repeat_interleave(per_policy)
    return knn_kl_divergence(
        particles, lam, k=k, self_normalized=self_normalized, particle_weights=share
    ).float()


def test_set_keys_renamed_and_unknown() -> None:
    td = make_batch()
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    loss_fn = OccupancyKLLoss(ae, SPEC, k=5)
    expected = loss_fn(td)["loss_occupancy_kl"]
    renamed = td.rename_key_("observation", "state").rename_key_(MASK_KEY, ("collector", "valid"))
    loss_fn.set_keys(observation="state", mask=("collector", "valid"))
    assert loss_fn.tensor_keys.observation == "state"
    torch.testing.assert_close(loss_fn(renamed)["loss_occupancy_kl"], expected)
    with pytest.raises(ValueError, match="not an accepted"):
        loss_fn.set_keys(obs="state")
    action_loss = ActionKLLoss(ae, SPEC)
    action_loss.set_keys(params="theta")
    out = action_loss(TensorDict(theta=td["params"], observation=torch.zeros(3, 4, 3)))
    assert out["loss_action_kl"].ndim == 0
    with pytest.raises(ValueError, match="not an accepted"):
        action_loss.set_keys(action="a")


@pytest.mark.parametrize("self_normalized", [True, False])
def test_perfect_reconstruction_gives_zero(self_normalized: bool) -> None:
    td = make_batch()
    out = OccupancyKLLoss(Identity(), SPEC, k=5, self_normalized=self_normalized)(td)
    assert out["loss_occupancy_kl"].item() == 0.0
    assert out["effective_sample_size"].item() == pytest.approx(td[MASK_KEY].numel() / 12)
    assert out["num_particles"].item() == int(td[MASK_KEY].sum())
    obs = td["observation"].nan_to_num(0.0).flatten(1, 2)
    action_out = ActionKLLoss(Identity(), SPEC)(TensorDict(params=td["params"], observation=obs))
    assert action_out["loss_action_kl"].item() == 0.0


@pytest.mark.parametrize(
    "action_std, bandwidth, stride, self_normalized, length_normalized, likelihood_stride",
    [
        ("fixed", 0.1, 1, True, True, 1),
        ("fixed", 0.5, 3, False, True, 1),
        ("fixed", 0.1, 2, False, False, 1),
        ("original", 0.1, 1, True, True, 1),
        ("original", 0.1, 1, False, True, 1),
        ("original", 0.1, 1, False, False, 1),
        ("policy", 0.1, 2, True, False, 1),
        ("fixed", 0.1, 1, False, True, 4),
        ("fixed", 0.1, 3, False, False, 2),
        ("original", 0.1, 2, False, True, 3),
        ("policy", 0.1, 1, False, True, 5),
    ],
)
def test_matches_direct_computation(
    action_std: str,
    bandwidth: float,
    stride: int,
    self_normalized: bool,
    length_normalized: bool,
    likelihood_stride: int,
) -> None:
    torch.manual_seed(0)
    spec = PolicySpec(
        obs_low=(-1.0, -2.0, 0.0), obs_high=(1.0, 6.0, 0.5), action_dim=2, hidden=(8,)
    )
    td = make_batch(spec, num_policies=3, num_traj=2, horizon=15)
    ae = PolicyAutoencoder(spec.num_params, 2)
    kwargs = {"action_std": action_std, "bandwidth": bandwidth, "particle_stride": stride}
    kwargs |= {"self_normalized": self_normalized, "length_normalized": length_normalized}
    kwargs |= {"likelihood_stride": likelihood_stride}
    out = OccupancyKLLoss(ae, spec, k=7, **kwargs)(td)
    expected = direct_occupancy_kl(ae, spec, td, 7, **kwargs)
    torch.testing.assert_close(out["loss_occupancy_kl"], expected, rtol=1e-4, atol=1e-4)
    assert out["loss_occupancy_kl"].item() > 0
    assert not out["effective_sample_size"].requires_grad
    lengths = td[MASK_KEY].sum(-1)
    assert out["num_particles"].item() == int(((lengths + stride - 1) // stride).sum())


def test_action_kl_matches_direct_computation() -> None:
    torch.manual_seed(0)
    td = make_batch()
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    obs = torch.rand(3, 5, 3) * 2 - 1
    out = ActionKLLoss(ae, SPEC)(TensorDict(params=td["params"], observation=obs, batch_size=[3]))
    recon = ae(td["params"])
    expected = torch.stack(
        [
            torch.distributions.kl_divergence(
                PolicyPopulation(SPEC, td["params"][i : i + 1]).distribution(obs[i]),
                PolicyPopulation(SPEC, recon[i : i + 1]).distribution(obs[i]),
            ).mean()
            for i in range(3)
        ]
    ).mean()
    torch.testing.assert_close(out["loss_action_kl"], expected)
    shared = ActionKLLoss(ae, SPEC)(TensorDict(params=td["params"], observation=obs[0]))
    expanded = TensorDict(params=td["params"], observation=obs[0].expand(3, 5, 3), batch_size=[3])
    torch.testing.assert_close(
        shared["loss_action_kl"], ActionKLLoss(ae, SPEC)(expanded)["loss_action_kl"]
    )


@pytest.mark.parametrize("stride", [1, 3])
def test_action_kl_trajectory_layout_compares_at_the_particles(stride: int) -> None:
    """Pooled valid states, every stride-th step of each trajectory: the particles' states."""
    torch.manual_seed(0)
    td = make_batch(num_policies=3, num_traj=2, horizon=12)
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    mask = td[MASK_KEY]
    time = torch.arange(mask.shape[-1]).expand_as(mask)
    states = td["observation"][mask & (time % stride == 0)]  # by hand, trajectory by trajectory
    expected = ActionKLLoss(ae, SPEC)(TensorDict(params=td["params"], observation=states))
    out = ActionKLLoss(ae, SPEC, particle_stride=stride)(td)
    torch.testing.assert_close(out["loss_action_kl"], expected["loss_action_kl"])
    particles = OccupancyKLLoss(ae, SPEC, k=5, particle_stride=stride)(td)["num_particles"]
    assert particles.item() == len(states)
    with pytest.raises(ValueError, match="particle_stride"):
        ActionKLLoss(ae, SPEC, particle_stride=0)


@pytest.mark.parametrize("action_std", ["fixed", "original"])
def test_prepared_batch_same_loss_and_gradient(action_std, monkeypatch) -> None:
    """``prepare`` writes the neighbors (and likelihoods) into the batch: bit-equal outputs."""
    td = make_batch()
    torch.manual_seed(0)
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    loss_fn = OccupancyKLLoss(ae, SPEC, k=5, action_std=action_std)
    computed = loss_fn(td)
    grads = torch.autograd.grad(computed["loss_occupancy_kl"], list(ae.parameters()))
    nbrs = loss_fn.neighbors(td)
    assert nbrs.shape == (int(td[MASK_KEY].sum()), 5)
    normalized = SPEC.normalize(td["observation"][td[MASK_KEY]])  # the policies' normalizer
    torch.testing.assert_close(nbrs, knn_indices(normalized, 5))
    keys = set(td.keys())
    state = {k: v.clone() for k, v in loss_fn.state_dict().items()}
    assert loss_fn.prepare(td) is td
    written = {"knn_neighbors"} | ({"behavior_log_prob"} if action_std == "fixed" else set())
    assert set(td.keys()) == keys | written  # the batch carries it, the loss holds nothing new
    assert all(torch.equal(v, state[k]) for k, v in loss_fn.state_dict().items())
    padded = td["knn_neighbors"]  # per policy, in order, padded with -1
    assert padded.shape[0] == td.batch_size[0] and padded.shape[-1] == 5
    assert torch.equal(padded.reshape(-1, 5)[padded.reshape(-1, 5)[:, 0] >= 0], nbrs)
    if action_std == "fixed":
        assert torch.equal(td["behavior_log_prob"], loss_fn.behavior_log_prob(td))
    searches = []
    from torchrl_opc.objectives import occupancy_kl

    monkeypatch.setattr(
        occupancy_kl, "knn_indices", lambda *args: searches.append(1) or knn_indices(*args)
    )
    for batch in (td, td.clone()):  # the inner steps, and a copy of the prepared batch
        prepared = loss_fn(batch)
        assert (prepared == computed.detach()).all()
        prepared_grads = torch.autograd.grad(prepared["loss_occupancy_kl"], list(ae.parameters()))
        assert all(torch.equal(a, b) for a, b in zip(grads, prepared_grads, strict=True))
    assert searches == []
    # without the entries (a keyword call passes the in_keys only) it searches itself
    loss_fn(**{k: td[k] for k in ("params", "observation", "action")}, collector_mask=td[MASK_KEY])
    assert searches == [1]
    # entries of another batch or other settings are refused, not served
    loss_fn.k = 4
    with pytest.raises(ValueError, match="knn_neighbors.*prepare"):
        loss_fn(td)
    loss_fn.k = 5
    other = make_batch(num_traj=1)
    other.update(td.select("knn_neighbors", *written - {"knn_neighbors"}))
    with pytest.raises(ValueError, match="prepare"):
        loss_fn(other)


def test_losses_expose_keys_and_take_keyword_tensors() -> None:
    td = make_batch()
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    loss_fn = OccupancyKLLoss(ae, SPEC, k=5)
    assert loss_fn.in_keys == ["params", "observation", "action", MASK_KEY]
    out = loss_fn(td)
    assert sorted(out.keys()) == sorted(loss_fn.out_keys)
    values = loss_fn(*(td[key] for key in loss_fn.in_keys))  # positional, in in_keys order
    assert all(torch.equal(v, out[key]) for v, key in zip(values, loss_fn.out_keys, strict=True))
    loss_fn.select_out_keys("loss_occupancy_kl", "effective_sample_size")
    assert sorted(loss_fn(td).keys()) == ["effective_sample_size", "loss_occupancy_kl"]
    loss, ess = loss_fn(**td.select(*loss_fn.in_keys).flatten_keys("_").to_dict())  # collector_mask
    assert torch.equal(loss, out["loss_occupancy_kl"])
    assert torch.equal(ess, out["effective_sample_size"])
    renamed = td.rename_key_("observation", ("next", "obs"))
    loss_fn.set_keys(observation=("next", "obs"))
    assert loss_fn.in_keys == ["params", ("next", "obs"), "action", MASK_KEY]
    assert torch.equal(loss_fn(renamed)["loss_occupancy_kl"], out["loss_occupancy_kl"])
    with pytest.raises(ValueError, match="knn_indices"):
        loss_fn.set_keys(knn_indices="nbrs")  # no longer an input key

    action_fn = ActionKLLoss(ae, SPEC)
    assert action_fn.in_keys == ["params", "observation", MASK_KEY]
    assert action_fn.out_keys == ["loss_action_kl"]
    flat = TensorDict(params=td["params"], observation=torch.rand(3, 5, 3), batch_size=[3])
    expected = action_fn(flat)["loss_action_kl"]
    assert torch.equal(action_fn(params=flat["params"], observation=flat["observation"]), expected)
    action_fn.set_keys(params="theta")
    assert action_fn.in_keys == ["theta", "observation", MASK_KEY]


def test_gradients_finite_hopper_magnitudes() -> None:
    spec = PolicySpec.for_env("hopper")
    assert spec.obs_dim == 11
    td = make_batch(spec, num_policies=2, num_traj=1, horizon=1000, low=-2.5, high=2.5, seed=1)
    torch.manual_seed(0)
    ae = PolicyAutoencoder.from_dataset(td["params"], 2)
    loss_fn = OccupancyKLLoss(ae, spec, k=30)
    out = loss_fn(loss_fn.prepare(td))
    assert torch.isfinite(out["loss_occupancy_kl"])
    out["loss_occupancy_kl"].backward()
    grads = [p.grad for p in ae.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)
    ae.zero_grad()
    obs = td["observation"].nan_to_num(0.0)[:, 0, :50]
    action_out = ActionKLLoss(ae, spec)(TensorDict(params=td["params"], observation=obs))
    action_out["loss_action_kl"].backward()
    assert all(torch.isfinite(p.grad).all() for p in ae.parameters())


def test_action_kl_adam_reduces_loss() -> None:
    torch.manual_seed(0)
    td = make_batch(num_policies=8)
    ae = PolicyAutoencoder.from_dataset(td["params"], 2)
    data = TensorDict(params=td["params"], observation=torch.rand(8, 32, 3) * 2 - 1, batch_size=[8])
    loss_fn = ActionKLLoss(ae, SPEC)
    opt = torch.optim.Adam(loss_fn.parameters(), lr=1e-2)
    first = loss_fn(data)["loss_action_kl"].item()
    for _ in range(40):
        opt.zero_grad()
        loss_fn(data)["loss_action_kl"].backward()
        opt.step()
    assert loss_fn(data)["loss_action_kl"].item() < 0.8 * first


def test_bad_shapes_raise() -> None:
    td = make_batch()
    loss_fn = OccupancyKLLoss(PolicyAutoencoder(SPEC.num_params, 2), SPEC, k=5)
    cases = {
        "params": td["params"][:, :-1],
        "observation": td["observation"][..., :2],
        "action": td["action"][..., :1],
        MASK_KEY: td[MASK_KEY].float(),
    }
    for key, bad in cases.items():
        broken = td.clone()
        broken.del_(key)
        broken = TensorDict({**broken.to_dict(), key: bad}, batch_size=[])
        with pytest.raises(ValueError, match=re.escape(str(key))):
            loss_fn(broken)
    with pytest.raises(KeyError, match="action"):
        loss_fn(td.exclude("action"))
    action_loss = ActionKLLoss(PolicyAutoencoder(SPEC.num_params, 2), SPEC)
    with pytest.raises(ValueError, match="observation"):
        action_loss(TensorDict(params=td["params"], observation=torch.zeros(3, 4, 2)))
    with pytest.raises(ValueError, match="observation"):
        action_loss(TensorDict(params=td["params"], observation=torch.zeros(2, 4, 3)))
    with pytest.raises(ValueError, match="params"):
        action_loss(TensorDict(params=td["params"][:, 1:], observation=torch.zeros(4, 3)))


class Fixed(nn.Module):
    """A "reconstruction" that returns given parameters (and owns a parameter)."""

    def __init__(self, params: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("params", params)
        self.unused = nn.Parameter(torch.zeros(()))

    def forward(self, params: torch.Tensor) -> torch.Tensor:
        return self.params + 0 * self.unused


def test_permuted_reconstruction_matches_the_mixture() -> None:
    td = make_batch(num_policies=3, num_traj=2, horizon=12)
    loss_fn = OccupancyKLLoss(Fixed(td["params"].roll(1, dims=0)), SPEC, k=5)
    assert loss_fn(td)["loss_occupancy_kl"].item() == pytest.approx(0.0, abs=1e-6)


def _heads(spec: PolicySpec) -> tuple[slice, slice]:
    """Slices of the mean head and of the log-std head in the flat parameter vector."""
    (out, inp), _ = spec.layer_shapes[-2:]
    size = out * inp + out
    std = slice(spec.num_params - size, spec.num_params)
    return slice(std.start - size, std.start), std


def _reconstructions(params: torch.Tensor, spec: PolicySpec) -> dict[tuple[str, str], torch.Tensor]:
    """Exact / zero / another policy's mean actions, each with several log-std patterns.

    "other": one policy from outside the batch for everyone; "collapsed": the
    batch's first policy for everyone. (A permutation of the batch would match
    the *mixture* occupancy exactly, and rightly score 0: OPC's objective is the
    mixture, not each policy, eq. 6.)
    """
    mean_head, std_head = _heads(spec)
    zero = params.clone()
    zero[:, mean_head] = 0
    outside = torch.empty(spec.num_params).uniform_(-2.5, 2.5, generator=torch.Generator())
    behaviors = {
        "exact": params,
        "zero": zero,
        "other": outside.expand_as(params),
        "collapsed": params[:1].expand_as(params),
    }
    out = {}
    for name, theta in behaviors.items():
        for std_name, bias in (("own", None), ("max", 50.0), ("min", -50.0)):
            recon = theta.clone()
            if bias is not None:  # log-std head: weights 0, bias saturating the squashing
                recon[:, std_head] = 0
                recon[:, std_head.stop - spec.action_dim :] = bias
            out[name, std_name] = recon
    return out


def test_default_loss_is_behavior_sensitive() -> None:
    """Exact mean actions beat zero actions and other policies' actions, whatever the stds."""
    spec = PolicySpec.for_env("reacher")
    td = make_batch(spec, num_policies=4, num_traj=3, horizon=50, low=-2.5, high=2.5, seed=3)
    losses = {
        key: OccupancyKLLoss(Fixed(recon), spec, k=10)(td)["loss_occupancy_kl"].item()
        for key, recon in _reconstructions(td["params"], spec).items()
    }
    worst_exact = max(v for (name, _), v in losses.items() if name == "exact")
    best_other = min(v for (name, _), v in losses.items() if name != "exact")
    assert worst_exact < best_other, losses
    assert worst_exact == 0.0  # the fixed kernel ignores the reconstructed stds


def _constant_policies(means: torch.Tensor, spec: PolicySpec = SPEC) -> torch.Tensor:
    """Policies whose mean action is ``means[i]`` in every state (mean-head weights 0)."""
    mean_head, _ = _heads(spec)
    params = torch.zeros(len(means), spec.num_params)
    params[:, mean_head.stop - spec.action_dim : mean_head.stop] = torch.atanh(means)
    return params


@pytest.mark.parametrize("self_normalized", [False, True])
def test_length_normalized_gives_every_policy_its_share(self_normalized: bool) -> None:
    """The same per-step error costs in proportion to the trajectory length, unless normalized.

    Two constant policies in separate state regions, with trajectories of 40 and
    10 steps; a reconstruction off by 0.1 in both action dims (1 nat per step
    with the 0.1 kernel) on one of them. With the sums (eq. 1), each particle of
    the wrong policy costs its trajectory's whole gap (40 or 10 nats: the weights
    of the right policy stay 1) times the policy's share 1/2; normalized (the
    default), both gaps are the mean length's, 25 nats.
    """
    num_traj, horizon = 3, 40
    means = torch.tensor([[0.5, 0.5], [-0.5, -0.5]])
    gen = torch.Generator().manual_seed(0)
    low = torch.tensor([-1.0, 0.6]).view(2, 1, 1, 1)  # policy 0 near -1, policy 1 near +1
    obs = low + 0.4 * torch.rand(2, num_traj, horizon, SPEC.obs_dim, generator=gen)
    mask = torch.arange(horizon) < torch.tensor([40, 10]).view(2, 1, 1)
    td = TensorDict(
        {
            "params": _constant_policies(means),
            "observation": obs,
            "action": means.view(2, 1, 1, 2).expand(2, num_traj, horizon, 2),
            MASK_KEY: mask.expand(2, num_traj, horizon),
        },
        batch_size=[2],
    )
    wrong = {p: _constant_policies(means + 0.1 * (torch.arange(2) == p)[:, None]) for p in (0, 1)}

    def loss(recon: torch.Tensor, **kwargs) -> float:
        loss_fn = OccupancyKLLoss(Fixed(recon), SPEC, k=10, **kwargs)
        return loss_fn(td)["loss_occupancy_kl"].item()

    sums = {"length_normalized": False}
    if self_normalized:  # a common factor is invisible: only the ordering is asserted
        assert loss(wrong[0], self_normalized=True, **sums) > loss(
            wrong[1], self_normalized=True, **sums
        )
        return
    assert loss(wrong[0], **sums) == pytest.approx(0.5 * 40, rel=1e-4)
    assert loss(wrong[1], **sums) == pytest.approx(0.5 * 10, rel=1e-4)
    for p in (0, 1):
        assert loss(wrong[p]) == pytest.approx(0.5 * 25, rel=1e-4)  # the default
        # every step costs alike here: a likelihood stride estimates the sums exactly
        for stride in (3, 7):
            assert loss(wrong[p], likelihood_stride=stride) == pytest.approx(0.5 * 25, rel=1e-4)
            assert loss(wrong[p], likelihood_stride=stride, **sums) == pytest.approx(
                0.5 * (40 if p == 0 else 10), rel=1e-4
            )
    exact = OccupancyKLLoss(Identity(), SPEC, k=10)(td)
    assert exact["loss_occupancy_kl"].item() == 0.0
    equal = make_batch(horizon=12).apply(lambda x: x[:, :, :6] if x.ndim > 2 else x)
    assert equal[MASK_KEY].all()  # equal lengths: normalizing changes nothing
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    torch.testing.assert_close(
        OccupancyKLLoss(ae, SPEC, k=5)(equal)["loss_occupancy_kl"],
        OccupancyKLLoss(ae, SPEC, k=5, **sums)(equal)["loss_occupancy_kl"],
    )


def test_paper_literal_likelihood_can_be_gamed() -> None:
    """With each policy's own std, zero actions at the top std beat a near-exact reconstruction.

    The failure that made the fixed kernel the default (the compression issue's table).
    """
    spec = PolicySpec.for_env("reacher")
    td = make_batch(spec, num_policies=4, num_traj=3, horizon=50, low=-2.5, high=2.5, seed=3)
    params = td["params"]
    near = params + 0.1 * torch.randn(params.shape, generator=torch.Generator().manual_seed(0))
    gamed = _reconstructions(params, spec)["zero", "max"]

    def loss(recon: torch.Tensor, **kwargs) -> float:
        return OccupancyKLLoss(Fixed(recon), spec, k=10, **kwargs)(td)["loss_occupancy_kl"].item()

    paper = {"action_std": "policy", "self_normalized": True}
    assert loss(gamed, **paper) < loss(near, **paper)
    assert loss(near) < loss(gamed)  # the default
    sums = {"self_normalized": True, "length_normalized": False}
    assert loss(near, **sums) < loss(gamed, **sums)
    # eq. 1's weights with lengths normalized: zero actions against saturated ones are
    # then equally wrong on every trajectory, which self-normalization cannot see
    assert loss(gamed, self_normalized=True) < loss(near, self_normalized=True)


def test_diagnostics() -> None:
    spec = PolicySpec.for_env("reacher")
    td = make_batch(spec, num_policies=3, num_traj=2, horizon=20, low=-2.5, high=2.5)
    recon = _reconstructions(td["params"], spec)
    exact = OccupancyKLLoss(Fixed(recon["exact", "max"]), spec, k=5)(td)
    assert exact["mean_action_error"].item() < 1e-6
    assert exact["log_std_at_bound"].item() == 1.0
    assert exact["own_match_fraction"].item() == 1.0
    permuted = OccupancyKLLoss(Fixed(td["params"].roll(1, dims=0)), spec, k=5)(td)
    assert permuted["loss_occupancy_kl"].item() == pytest.approx(0.0, abs=1e-6)
    assert permuted["own_match_fraction"].item() == 0.0  # the mixture matched, no policy
    zero = OccupancyKLLoss(Fixed(recon["zero", "own"]), spec, k=5)(td)
    actions = td["action"][td[MASK_KEY]]
    torch.testing.assert_close(zero["mean_action_error"], actions.pow(2).mean().sqrt())


def test_bad_options_raise() -> None:
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    with pytest.raises(ValueError, match="action_std"):
        OccupancyKLLoss(ae, SPEC, action_std="learned")
    for bad in (0.0, -1.0, float("nan"), float("inf"), "0.1"):
        with pytest.raises(ValueError, match="bandwidth"):
            OccupancyKLLoss(ae, SPEC, bandwidth=bad)
    with pytest.raises(ValueError, match="particle_stride"):
        OccupancyKLLoss(ae, SPEC, particle_stride=0)
    with pytest.raises(ValueError, match="likelihood_stride"):
        OccupancyKLLoss(ae, SPEC, likelihood_stride=0)
    with pytest.raises(TypeError, match="length_normalized"):
        OccupancyKLLoss(ae, SPEC, length_normalized=1)


@pytest.mark.parametrize("action_std", ["fixed", "original", "policy"])
def test_gradient_equals_the_full_computation(action_std: str) -> None:
    """Pairs scored without autograd (zero posterior weight) change neither value nor gradient."""
    spec = PolicySpec.for_env("reacher")
    td = make_batch(spec, num_policies=3, num_traj=2, horizon=60, low=-2.5, high=2.5, seed=4)
    grads = []
    for compute in ("loss", "direct"):
        torch.manual_seed(0)
        ae = PolicyAutoencoder.from_dataset(td["params"], 2)
        if compute == "loss":
            value = OccupancyKLLoss(ae, spec, k=7, action_std=action_std)(td)["loss_occupancy_kl"]
        else:
            value = direct_occupancy_kl(ae, spec, td, 7, action_std=action_std)
        value.backward()
        grads.append((value.detach(), [p.grad.clone() for p in ae.parameters()]))
    (value, loss_grads), (expected, direct_grads) = grads
    torch.testing.assert_close(value, expected, rtol=1e-4, atol=1e-4)
    scale = max(g.abs().max().item() for g in direct_grads)  # float32 steps: relative atol
    for got, want in zip(loss_grads, direct_grads, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-6 * scale)
    assert any(g.abs().sum() > 0 for g in loss_grads)


def test_self_normalized_fixed_kernel_is_gamed_by_equally_wrong_actions() -> None:
    """Saturated actions (random policies are): zero actions are equally wrong everywhere.

    With self-normalized weights (eq. 1) every trajectory then gets the same
    weight and the loss nearly vanishes; with the mixture ratios it stays of the
    order of the per-trajectory action error.
    """
    spec = PolicySpec.for_env("reacher")
    full = make_batch(spec, num_policies=5, num_traj=4, horizon=50, low=-8.0, high=8.0, seed=5)
    td = full.apply(lambda x: x[:, :, :25] if x.ndim > 2 else x)  # equal lengths: all valid
    assert td[MASK_KEY].all()
    actions = td["action"]
    assert (actions.abs() > 0.99).float().mean() > 0.9
    zero = _reconstructions(td["params"], spec)["zero", "own"]
    error = (actions.pow(2).sum((-1, -2)) / (2 * 0.1**2)).mean().item()  # nats per trajectory
    paper = OccupancyKLLoss(Fixed(zero), spec, k=10, self_normalized=True)(td)
    paper = paper["loss_occupancy_kl"].item()
    ratio = OccupancyKLLoss(Fixed(zero), spec, k=10)(td)  # the default
    assert paper < 0.05 * error
    assert ratio["loss_occupancy_kl"].item() > 0.5 * error


@pytest.mark.parametrize("move", ["float", "double", "deepcopy"])  # a device: test_device.py
def test_the_loss_survives_moves_before_and_after_prepare(move: str) -> None:
    import copy

    torch.manual_seed(0)
    td = make_batch(SPEC, num_policies=3, num_traj=2, horizon=15)
    moves = {
        "float": lambda m: m.float(),
        "double": lambda m: m.double(),
        "deepcopy": copy.deepcopy,
    }
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    reference = moves[move](OccupancyKLLoss(copy.deepcopy(ae), SPEC, k=5))(td)
    prepared = OccupancyKLLoss(copy.deepcopy(ae), SPEC, k=5)
    prepared.prepare(td)
    prepared = moves[move](prepared)
    out = prepared(td)
    torch.testing.assert_close(out["loss_occupancy_kl"], reference["loss_occupancy_kl"])
    dtype = torch.float64 if move == "double" else torch.float32
    for key, value in out.items():  # every output in the autoencoder's dtype
        assert value.dtype == (torch.int64 if key == "num_particles" else dtype), key


@pytest.mark.parametrize("loss_class", [OccupancyKLLoss, ActionKLLoss])
def test_losses_are_not_functional_and_give_their_stateful_net(loss_class) -> None:
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    loss_fn = loss_class(ae, SPEC)
    # not functional: the loss trains the autoencoder's own parameters, no functional copies
    assert [id(p) for p in loss_fn.parameters()] == [id(p) for p in ae.parameters()]
    assert loss_fn.get_stateful_net("autoencoder") is ae  # the module itself, trained in place
    other = PolicyAutoencoder(SPEC.num_params, 2)
    loss_fn.from_stateful_net("autoencoder", other)
    assert all(torch.equal(a, b) for a, b in zip(ae.parameters(), other.parameters(), strict=True))


def test_action_loss_reductions() -> None:
    td = make_batch()
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    mean = ActionKLLoss(ae, SPEC)(td)["loss_action_kl"]
    per_policy = ActionKLLoss(ae, SPEC, reduction="none")(td)["loss_action_kl"]
    total = ActionKLLoss(ae, SPEC, reduction="sum")(td)["loss_action_kl"]
    assert per_policy.shape == (td.batch_size[0],)  # one value per policy of the batch
    torch.testing.assert_close(per_policy.mean(), mean)
    torch.testing.assert_close(per_policy.sum(), total)
    with pytest.raises(ValueError, match="reduction"):
        ActionKLLoss(ae, SPEC, reduction="max")


def test_occupancy_loss_reductions_reduce_the_per_policy_term() -> None:
    """TorchRL's ``reduction``: over the per-policy term; eq. 1's mixture term is one number."""
    td = make_batch()
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    out = {
        reduction: OccupancyKLLoss(ae, SPEC, k=5, per_policy_weight=1.0, reduction=reduction)(td)
        for reduction in ("mean", "sum", "none")
    }
    per_policy = out["none"]["loss_per_policy_kl"]
    assert per_policy.shape == (td.batch_size[0],)  # one value per policy of the batch
    torch.testing.assert_close(per_policy.mean(), out["mean"]["loss_per_policy_kl"])
    torch.testing.assert_close(per_policy.sum(), out["sum"]["loss_per_policy_kl"])
    for reduction in ("sum", "none"):
        assert torch.equal(out[reduction]["loss_occupancy_kl"], out["mean"]["loss_occupancy_kl"])
    with pytest.raises(ValueError, match="reduction"):
        OccupancyKLLoss(ae, SPEC, reduction="max")


def direct_per_policy_kl(
    autoencoder: nn.Module, spec: PolicySpec, td: TensorDict, bandwidth: float = 0.1
) -> torch.Tensor:
    """``[P]``: each reconstruction on its own policy's trajectories, step by step: the mean
    over the policy's trajectories of ``sum_t ||a_t - mean_hat(s_t)||^2 / (2 bandwidth^2)``,
    each tempered to the batch's mean valid length (the default ``length_normalized``)."""
    params, obs, action, mask = td["params"], td["observation"], td["action"], td[MASK_KEY]
    recon = autoencoder(params)
    mean_length = mask.sum(-1).double().mean()
    per_policy = []
    for i in range(len(params)):
        terms = []
        for j in range(obs.shape[1]):
            s, a = obs[i, j][mask[i, j]], action[i, j][mask[i, j]]
            mean = PolicyPopulation(spec, recon[i : i + 1]).mean_action(s)[0]
            gap = ((a - mean).double().pow(2).sum() / (2 * bandwidth**2)) * mean_length / len(s)
            terms.append(gap)
        per_policy.append(torch.stack(terms).mean())
    return torch.stack(per_policy)


def test_per_policy_kl_matches_direct_computation_and_its_gradient() -> None:
    """The per-policy term is the trajectory KL of each reconstruction on its own policy's
    trajectories (fixed kernel, mean-action data): value and gradient of a direct loop."""
    spec = PolicySpec.for_env("reacher")
    td = make_batch(spec, num_policies=3, num_traj=2, horizon=40, low=-2.5, high=2.5, seed=5)
    grads = []
    for compute in ("loss", "direct"):
        torch.manual_seed(0)
        ae = PolicyAutoencoder.from_dataset(td["params"], 2)
        if compute == "loss":
            out = OccupancyKLLoss(ae, spec, k=5, per_policy_weight=0.5)(td)
            value = out["loss_per_policy_kl"]
            torch.testing.assert_close(value.detach(), 0.5 * out["per_policy_kl"])
        else:
            value = 0.5 * direct_per_policy_kl(ae, spec, td).mean().float()
        value.backward()
        grads.append((value.detach(), [p.grad.clone() for p in ae.parameters()]))
    (value, loss_grads), (expected, direct_grads) = grads
    torch.testing.assert_close(value, expected, rtol=1e-4, atol=1e-4)
    assert value > 1.0  # an untrained autoencoder is far from every policy
    scale = max(g.abs().max().item() for g in direct_grads)
    for got, want in zip(loss_grads, direct_grads, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-5 * scale)


def test_per_policy_kl_tells_a_permutation_from_the_policies() -> None:
    """The mixture term cannot tell a permuted batch from the exact one; the per-policy term
    does, and is 0 at the exact reconstruction only."""
    td = make_batch(num_policies=3, num_traj=2, horizon=12)
    exact = OccupancyKLLoss(Fixed(td["params"]), SPEC, k=5, per_policy_weight=1.0)(td)
    permuted = OccupancyKLLoss(Fixed(td["params"].roll(1, 0)), SPEC, k=5, per_policy_weight=1.0)(td)
    assert exact["per_policy_kl"].item() == pytest.approx(0.0, abs=1e-6)
    assert permuted["loss_occupancy_kl"].item() == pytest.approx(0.0, abs=1e-6)
    assert permuted["per_policy_kl"].item() > 1.0


def test_per_policy_weight_zero_is_the_mixture_loss() -> None:
    """Weight 0 (the default): the term is a detached 0, the mixture loss and its gradient are
    those of the paper's loss, and the diagnostic is still reported."""
    td = make_batch(num_policies=3, num_traj=2, horizon=12)
    torch.manual_seed(0)
    ae = PolicyAutoencoder.from_dataset(td["params"], 2)
    out = OccupancyKLLoss(ae, SPEC, k=5)(td)
    assert out["loss_per_policy_kl"].item() == 0.0
    assert not out["loss_per_policy_kl"].requires_grad
    assert out["per_policy_kl"].item() > 0
    weighted = OccupancyKLLoss(ae, SPEC, k=5, per_policy_weight=2.0)(td)
    torch.testing.assert_close(weighted["loss_occupancy_kl"], out["loss_occupancy_kl"])
    torch.testing.assert_close(weighted["loss_per_policy_kl"].detach(), 2 * out["per_policy_kl"])


def test_per_policy_weight_refused() -> None:
    ae = PolicyAutoencoder(SPEC.num_params, 2)
    for bad in (-0.1, float("nan"), float("inf"), "1", True):
        with pytest.raises(ValueError, match="per_policy_weight"):
            OccupancyKLLoss(ae, SPEC, per_policy_weight=bad)


def test_priority_is_each_policys_kl_and_weights_correct_both_terms() -> None:
    """``forward`` writes each policy's own KL as its priority (a direct loop); with
    ``priority_weight`` in the batch, the per-policy term is the weighted mean and eq. 1's
    mixture weighs each policy by its weight (the direct computation with those shares);
    weights all equal change nothing, and ``use_prioritized_weights=False`` ignores them."""
    spec = PolicySpec.for_env("reacher")
    td = make_batch(spec, num_policies=3, num_traj=2, horizon=40, low=-2.5, high=2.5, seed=5)
    torch.manual_seed(0)
    ae = PolicyAutoencoder.from_dataset(td["params"], 2)
    loss_fn = OccupancyKLLoss(ae, spec, k=5, per_policy_weight=1.0)
    with torch.no_grad():
        each = direct_per_policy_kl(ae, spec, td)
        plain = loss_fn(td)
        torch.testing.assert_close(td["td_error"], each.clamp_min(0), rtol=1e-4, atol=1e-4)
        assert td["td_error"].dtype == torch.float64 and not td["td_error"].requires_grad
        weights = torch.tensor([0.2, 1.0, 0.5])
        weighted = loss_fn(td.clone().set("priority_weight", weights))
        torch.testing.assert_close(
            weighted["loss_per_policy_kl"].double(),
            (weights.double() * each).sum() / weights.sum(),
            rtol=1e-4,
            atol=1e-4,
        )
        torch.testing.assert_close(weighted["per_policy_kl"], plain["per_policy_kl"])
        expected = direct_occupancy_kl(ae, spec, td, k=5, policy_weights=weights)
        torch.testing.assert_close(weighted["loss_occupancy_kl"], expected, rtol=1e-4, atol=1e-4)
        assert not torch.isclose(weighted["loss_occupancy_kl"], plain["loss_occupancy_kl"])
        equal = loss_fn(td.clone().set("priority_weight", torch.full((3,), 0.3)))
        torch.testing.assert_close(equal["loss_occupancy_kl"], plain["loss_occupancy_kl"])
        torch.testing.assert_close(equal["loss_per_policy_kl"], plain["loss_per_policy_kl"])
        loss_fn.use_prioritized_weights = False
        ignored = loss_fn(td.clone().set("priority_weight", weights))
        torch.testing.assert_close(ignored["loss_occupancy_kl"], plain["loss_occupancy_kl"])


def test_bad_priority_weights_refused() -> None:
    td = make_batch(num_policies=3, num_traj=2, horizon=12)
    loss_fn = OccupancyKLLoss(PolicyAutoencoder(SPEC.num_params, 2), SPEC, k=5)
    for bad in (
        torch.ones(3, 2),
        torch.ones(3, dtype=torch.int64),
        torch.tensor([1.0, 0.0, 1.0]),
        torch.tensor([1.0, float("nan"), 1.0]),
    ):
        with pytest.raises(ValueError, match="priority_weight"):
            loss_fn(td.clone().set("priority_weight", bad))


@pytest.mark.parametrize("loss_class", [OccupancyKLLoss, ActionKLLoss])
def test_an_autoencoder_of_another_size_is_refused_at_construction(loss_class) -> None:
    """A spec of other policies was accepted until the loss's first use."""
    with pytest.raises(ValueError, match=r"policies of 100 parameters.*policy_spec's have"):
        loss_class(PolicyAutoencoder(100, 2), SPEC)
    loss_class(PolicyAutoencoder(SPEC.num_params, 2), SPEC)  # the right size
