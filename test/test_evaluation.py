"""Tests of the rollout yardstick (``torchrl_opc.evaluation``)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_opc.data import MASK_KEY
from torchrl_opc.envs import TASKS
from torchrl_opc.evaluation import (
    CompressionYardstick,
    KeepMeasure,
    box_grid,
    compression_yardstick,
    keep_fractions,
    latent_grid,
    occupancy_divergences,
    return_fraction,
    rollout_policies,
    task_returns,
)
from torchrl_opc.modules import PolicyAutoencoder, PolicyPopulation, PolicySpec


def _params(env_name: str, num: int, seed: int = 0) -> torch.Tensor:
    spec = PolicySpec.for_env(env_name)
    return PolicyPopulation.uniform(spec, num, generator=torch.Generator().manual_seed(seed)).params


def test_rollouts_share_initial_states_and_match_the_policies() -> None:
    a, b = _params("hopper", 4, seed=0), _params("hopper", 4, seed=1)
    first = rollout_policies("hopper", a, trajectories_per_policy=3, seed=5)
    again = rollout_policies("hopper", a, trajectories_per_policy=3, seed=5)
    other = rollout_policies("hopper", b, trajectories_per_policy=3, seed=5)
    assert first.batch_size == (4, 3, 1000)
    assert (first == again).all()
    torch.testing.assert_close(first["observation"][:, :, 0], other["observation"][:, :, 0])
    assert not torch.equal(first["observation"][0, 0, 0], first["observation"][0, 1, 0])
    # every valid action is the policy's mean action at that state
    spec = PolicySpec.for_env("hopper")
    mask = first[MASK_KEY][1]
    mean = PolicyPopulation(spec, a[1:2]).mean_action(first["observation"][1][mask])[0]
    torch.testing.assert_close(first["action"][1][mask], mean)


def test_rollouts_in_groups(monkeypatch) -> None:
    monkeypatch.setattr("torchrl_opc.evaluation.MAX_SLOTS", 4)  # 2 policies per env
    a, b = _params("reacher", 5, seed=0), _params("reacher", 5, seed=1)
    first = rollout_policies("reacher", a, trajectories_per_policy=2, seed=0)
    other = rollout_policies("reacher", b, trajectories_per_policy=2, seed=0)
    assert first.batch_size == (5, 2, 50) and bool(first[MASK_KEY].all())
    torch.testing.assert_close(first["observation"][:, :, 0], other["observation"][:, :, 0])
    assert not torch.equal(first["observation"][0, :, 0], first["observation"][2, :, 0])


def test_yardstick_identity_vs_other_behavior() -> None:
    params = _params("reacher", 20)
    exact = compression_yardstick("reacher", params, params, trajectories_per_policy=3)
    for task in TASKS["reacher"]:
        assert exact["return_error", task].item() == 0.0
        assert exact["return_original", task] == exact["return_reconstructed", task]
    assert abs(exact["kl_forward"].item()) < 1.0
    other = compression_yardstick("reacher", params, _params("reacher", 20, seed=1))
    assert other["kl_forward"].item() > exact["kl_forward"].item() + 1.0
    assert other["kl_reverse"].item() > exact["kl_reverse"].item() + 1.0
    assert other["kl_per_policy"].item() > exact["kl_per_policy"].item() + 1.0
    assert sum(other["return_error", task].item() for task in TASKS["reacher"]) > 0


def test_occupancy_divergences_grow_with_the_shift() -> None:
    spec = PolicySpec.for_env("mountain_car")
    rollouts = rollout_policies("mountain_car", _params("mountain_car", 8), seed=0)
    shifted = rollouts.clone()
    values = []
    for shift in (0.0, 0.05, 0.2):
        shifted["observation"] = rollouts["observation"] + torch.tensor([shift, 0.0])
        values.append(occupancy_divergences(rollouts, shifted, spec)["kl_forward"].item())
    assert values[0] < values[1] < values[2]
    with pytest.raises(ValueError, match="same policies"):
        occupancy_divergences(rollouts, rollouts[:3], spec)
    with pytest.raises(ValueError, match="jitter"):
        occupancy_divergences(rollouts, rollouts, spec, jitter=0.0)


def test_mixtures_give_every_policy_an_equal_share() -> None:
    """d_Psi = 1/M sum_i d_i: a policy's weight in the mixture does not grow with its steps.

    Policy 0 lives near -0.5, policy 1 near +0.5 (normalized units); the
    reconstructions swap their episode lengths (200 and 50 steps) but not where
    they live, so their mixture is the same (pooled steps would put 80 % of one
    mixture and 20 % of the other near -0.5: a KL of 0.6 ln 4 = 0.83).
    """
    spec = PolicySpec.for_env("mountain_car")
    gen = torch.Generator().manual_seed(0)
    half_width = (torch.tensor(spec.obs_high) - torch.tensor(spec.obs_low)) / 2
    mid = (torch.tensor(spec.obs_high) + torch.tensor(spec.obs_low)) / 2

    def rollouts(lengths: list[int], centers: list[float]) -> TensorDict:
        center = torch.tensor(centers)[:, None, None, None]
        normalized = center + 0.1 * torch.randn(2, 1, 200, 2, generator=gen)
        mask = torch.arange(200) < torch.tensor(lengths)[:, None, None]
        return TensorDict(
            {"observation": mid + half_width * normalized, MASK_KEY: mask}, batch_size=[2, 1, 200]
        )

    original = rollouts([200, 50], [-0.5, 0.5])
    swapped = rollouts([50, 200], [-0.5, 0.5])
    out = occupancy_divergences(original, swapped, spec, jitter=0.05, max_particles=4000)
    assert abs(out["kl_forward"].item()) < 0.3 and abs(out["kl_reverse"].item()) < 0.3
    collapsed = rollouts([200, 50], [-0.5, -0.5])  # both where policy 0 lives
    out = occupancy_divergences(original, collapsed, spec, jitter=0.05, max_particles=4000)
    assert out["kl_forward"].item() > 1.0


def test_yardstick_callable_and_bad_input() -> None:
    params = _params("mountain_car", 5)
    yardstick = CompressionYardstick("mountain_car", params, trajectories_per_policy=1)
    out = yardstick(PolicyAutoencoder.from_dataset(params, latent_dim=2))
    assert torch.isfinite(out["kl_forward"]) and out["return_error"].batch_size == ()
    with pytest.raises(ValueError, match="reconstructed"):
        compression_yardstick("mountain_car", params, params[:2])
    with pytest.raises(ValueError, match="params"):
        rollout_policies("mountain_car", params[0])
    with pytest.raises(ValueError, match="trajectories_per_policy"):
        rollout_policies("mountain_car", params, trajectories_per_policy=0)


def test_latent_grid_spans_the_codes_box_row_major() -> None:
    encoded = torch.tensor([[0.0, -1.0, 2.0], [3.0, 1.0, 4.0], [1.0, 0.0, 3.0]])
    codes, box = latent_grid(encoded, 4)
    assert box.tolist() == [[0.0, 3.0], [-1.0, 1.0], [2.0, 4.0]]
    expected = [  # a direct loop: the first coordinate is the slowest
        [lo + (hi - lo) * step / 3 for (lo, hi), step in zip(box.tolist(), (i, j, k), strict=True)]
        for i in range(4)
        for j in range(4)
        for k in range(4)
    ]
    torch.testing.assert_close(codes, torch.tensor(expected))
    torch.testing.assert_close(box_grid(box, 4), codes)
    with pytest.raises(ValueError, match=r"box must be \[d, 2\]"):
        box_grid(torch.zeros(3), 4)
    with pytest.raises(ValueError, match="size"):
        box_grid(box, 0)


def test_keep_fractions_match_a_direct_loop() -> None:
    gen = torch.Generator().manual_seed(3)
    original = TensorDict(
        a=torch.randn(40, generator=gen) * 10 + 30,
        b=-torch.rand(40, generator=gen) - 1,
        batch_size=[40],
    )
    reconstructed = TensorDict(
        a=torch.randn(40, generator=gen) * 10 + 20,
        b=-torch.rand(40, generator=gen) * 3,
        batch_size=[40],
    )
    kept = keep_fractions(original, reconstructed, top=7)
    for task in ("a", "b"):
        pairs = sorted(
            zip(original[task].tolist(), reconstructed[task].tolist(), strict=True), reverse=True
        )
        best = pairs[0][0]
        fractions = [1 - (best - r) / abs(best) for _, r in pairs[:7]]
        assert kept["best_original", task].item() == pytest.approx(best)
        assert kept["best_reconstructed", task].item() == pytest.approx(pairs[0][1])
        assert kept["keep_best", task].item() == pytest.approx(fractions[0])
        assert kept["keep_top", task].item() == pytest.approx(max(fractions))
    # a negative best: 10 % of its size below it is 90 %, above it more than 100 %
    assert return_fraction(
        torch.tensor([-11.0, -5.0]), torch.tensor(-10.0)
    ).tolist() == pytest.approx([0.9, 1.5])
    assert torch.isnan(return_fraction(torch.tensor(1.0), torch.tensor(0.0)))
    with pytest.raises(ValueError, match="same policies and tasks"):
        keep_fractions(original, reconstructed[:5])
    with pytest.raises(ValueError, match="top"):
        keep_fractions(original, reconstructed, top=0)


class _Constant(torch.nn.Module):
    """Every policy reconstructed as the same one."""

    def __init__(self, theta: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("theta", theta)

    def forward(self, params: torch.Tensor) -> torch.Tensor:
        return self.theta.expand_as(params)


def test_keep_measure_ranks_the_dataset_and_judges_the_best() -> None:
    params = _params("reacher", 30, seed=2)
    keep = KeepMeasure("reacher", params, top=4, trajectories_per_policy=2, seed=1)
    ranking = task_returns(
        "reacher", rollout_policies("reacher", params, trajectories_per_policy=2, seed=1)
    )
    for task in TASKS["reacher"]:
        assert keep.top_indices[task].tolist() == ranking[task].topk(4).indices.tolist()
    exact = keep(torch.nn.Identity())
    for task in TASKS["reacher"]:
        assert exact["keep_best", task].item() == 1.0 and exact["keep_top", task].item() == 1.0
    # everyone reconstructed as the best clockwise policy: it keeps that one (same initial
    # states, same return), and loses the best of a task it is poor at
    best = keep.top_indices["clockwise"][0]
    collapsed = keep(_Constant(params[best]))
    assert collapsed["keep_best", "clockwise"].item() == 1.0
    assert min(collapsed["keep_top", task].item() for task in TASKS["reacher"]) < 0.5
    # the originals roll out once: a second call gives the same numbers
    assert (keep(_Constant(params[best])) == collapsed).all()
    with pytest.raises(ValueError, match="reconstruct"):
        keep(torch.nn.Linear(params.shape[1], 3))


def test_yardstick_reports_the_keep_measure_of_its_policies() -> None:
    params = _params("reacher", 10, seed=4)
    exact = compression_yardstick("reacher", params, params, trajectories_per_policy=2)
    zero = params.clone()
    zero[:, :-66] = 0
    worse = compression_yardstick("reacher", params, zero, trajectories_per_policy=2)
    for task in TASKS["reacher"]:
        assert exact["keep_best", task].item() == 1.0
        assert exact["best_original", task] == worse["best_original", task]
    assert min(worse["keep_top", task].item() for task in TASKS["reacher"]) < 1.0
