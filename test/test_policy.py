import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector

from torchrl_opc.envs import make_env
from torchrl_opc.modules import PolicyMLP, PolicyPopulation, PolicySpec

PAPER_NUM_PARAMS = {"mountain_car": 1218, "reacher": 1412, "hopper": 1638}


def population(env_name, num_policies, seed=0, **kwargs):
    spec = PolicySpec.for_env(env_name)
    return PolicyPopulation.uniform(
        spec, num_policies, generator=torch.Generator().manual_seed(seed), **kwargs
    )


@pytest.mark.parametrize("env_name", list(PAPER_NUM_PARAMS))
def test_num_params_match_paper(env_name):
    spec = PolicySpec.for_env(env_name)
    assert spec.num_params == PAPER_NUM_PARAMS[env_name]
    assert sum(p.numel() for p in PolicyMLP(spec).parameters()) == PAPER_NUM_PARAMS[env_name]
    env = make_env(env_name)
    assert spec.obs_dim == env.observation_spec["observation"].shape[-1]
    assert spec.action_dim == env.action_spec.shape[-1]


def test_normalization_maps_bounds_to_unit_interval():
    spec = PolicySpec.for_env("hopper")
    low, high = torch.tensor(spec.obs_low), torch.tensor(spec.obs_high)
    torch.testing.assert_close(spec.normalize(low), -torch.ones(11))
    torch.testing.assert_close(spec.normalize(high), torch.ones(11))
    torch.testing.assert_close(spec.normalize((low + high) / 2), torch.zeros(11))


def test_uniform_init_is_seeded_and_bounded():
    a, b, c = population("reacher", 7, 1), population("reacher", 7, 1), population("reacher", 7, 2)
    assert torch.equal(a.params, b.params)
    assert not torch.equal(a.params, c.params)
    assert a.params.min() >= -2.5 and a.params.max() <= 2.5
    assert a.params.std() > 1.0  # spread over the interval, std of U(-2.5, 2.5) is 1.44


@pytest.mark.parametrize("env_name", list(PAPER_NUM_PARAMS))
def test_batched_evaluation_matches_each_plain_module(env_name):
    pop = population(env_name, 6)
    obs = torch.randn(6, 9, pop.policy_spec.obs_dim) * 2
    mean, log_std = pop.distribution_params(obs)
    for i in range(len(pop)):
        ref_mean, ref_log_std = pop.to_module(i)(obs[i])
        # float32 sums of 32 terms of size ~100 (weights in +-2.5) in another order
        torch.testing.assert_close(mean[i], ref_mean, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(log_std[i], ref_log_std, atol=1e-4, rtol=1e-4)
    assert mean.abs().max() <= 1
    assert (
        log_std.min() >= pop.policy_spec.log_std_min
        and log_std.max() <= pop.policy_spec.log_std_max
    )


def test_shared_states_are_broadcast_to_every_policy():
    pop = population("hopper", 4)
    obs = torch.randn(5, 11)
    torch.testing.assert_close(pop.mean_action(obs), pop.mean_action(obs.expand(4, 5, 11)))


# Specs whose hidden sizes leave tails in the elementwise kernels' vector loops (5, 7), beside
# the paper's; scales whose weights saturate the heads (the paper's 2.5) or do not (0.3).
ACTING_SPECS = {
    "hopper": PolicySpec.for_env("hopper"),
    "odd_hidden": PolicySpec((-1.0,) * 3, (1.0,) * 3, action_dim=2, hidden=(5, 7)),
}


@pytest.mark.parametrize("num_threads", [1, 2])
@pytest.mark.parametrize("scale", [2.5, 0.3])
@pytest.mark.parametrize("spec_name", list(ACTING_SPECS))
def test_a_policys_action_does_not_depend_on_the_batch_it_acts_in(spec_name, scale, num_threads):
    # The promise behind bit-identical stores: policy p's action at a state is the same float
    # alone, among 3 slots or among 1,000, whatever the other slots' policies or the threads.
    spec = ACTING_SPECS[spec_name]
    gen = torch.Generator().manual_seed(4)
    pop = PolicyPopulation.uniform(spec, 40, -scale, scale, generator=gen)
    low, high = torch.tensor(spec.obs_low), torch.tensor(spec.obs_high)
    states = (
        low
        + (high - low) * torch.rand(1000, spec.obs_dim, generator=gen) * 1.4
        - 0.2 * (high - low)
    )
    ids = torch.randint(0, 40, (1000,), generator=gen)
    previous = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        alone = torch.cat(
            [
                pop[int(p)](TensorDict(observation=s[None], batch_size=[1]))["action"]
                for s, p in zip(states[:60], ids[:60], strict=True)
            ]
        )
        for num_slots in (1, 3, 7, 64, 1000):
            batches = [
                TensorDict(observation=states[i : i + num_slots], policy_id=ids[i : i + num_slots])
                for i in range(0, 60, num_slots)
            ]
            actions = torch.cat([pop(td.auto_batch_size_())["action"] for td in batches])[:60]
            assert torch.equal(actions, alone), num_slots
        # policy-major blocks, no "policy_id": policy p acts on every slot of its block
        block = pop(TensorDict(observation=states[:1].expand(40, 1, -1).reshape(40, -1)))
        single = torch.cat(
            [pop[p](TensorDict(observation=states[:1]))["action"] for p in range(40)]
        )
        assert torch.equal(block.auto_batch_size_()["action"], single)
    finally:
        torch.set_num_threads(previous)


def test_log_prob_matches_torch_distributions_and_is_differentiable():
    pop = population("reacher", 3)
    params = pop.params.clone().double().requires_grad_(True)
    pop = PolicyPopulation(pop.policy_spec, params)
    obs = torch.randn(3, 4, 6, dtype=torch.float64)
    action = torch.rand(3, 4, 2, dtype=torch.float64) * 2 - 1
    log_prob = pop.log_prob(obs, action)
    assert log_prob.shape == (3, 4)
    for i in range(3):
        module = pop.to_module(i).double()
        mean, log_std = module(obs[i])
        ref = torch.distributions.Normal(mean, log_std.exp()).log_prob(action[i]).sum(-1)
        torch.testing.assert_close(log_prob[i], ref.detach())
    (grad,) = torch.autograd.grad(log_prob.sum(), params)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    # gradcheck away from tanh saturation, where finite differences are ill-conditioned
    small = (params[:1].detach() * 0.2).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda p: PolicyPopulation(pop.policy_spec, p).log_prob(obs[:1], action[:1]), (small,)
    )


def test_wrong_shapes_raise_value_errors():
    spec = PolicySpec.for_env("mountain_car")
    with pytest.raises(ValueError, match=r"\[M >= 1, 1218\].*\[4, 1000\]"):
        PolicyPopulation(spec, torch.zeros(4, 1000))
    with pytest.raises(ValueError, match=r"\[M >= 1, 1218\].*\[1218\]"):
        PolicyPopulation(spec, torch.zeros(1218))
    with pytest.raises(TypeError, match="params"):
        PolicyPopulation(spec, [0.0] * 1218)
    for dtype in (torch.int64, torch.bool):  # integer parameters gave NaN observations
        with pytest.raises(TypeError, match=f"params must be a floating-point.*{dtype}"):
            PolicyPopulation(spec, torch.zeros(3, 1218, dtype=dtype))
    pop = PolicyPopulation(spec, torch.zeros(4, 1218))
    with pytest.raises(ValueError, match="observation"):
        pop.mean_action(torch.zeros(4, 3, 5))
    with pytest.raises(ValueError, match="4 policies"):
        pop.mean_action(torch.zeros(3, 3, 2))
    with pytest.raises(ValueError, match="split evenly"):
        pop(TensorDict(observation=torch.zeros(6, 2), batch_size=[6]))
    with pytest.raises(ValueError, match="obs_high"):
        PolicySpec(obs_low=(0.0,), obs_high=(0.0,), action_dim=1)


def test_population_acts_policy_major_in_a_batched_env():
    pop = population("mountain_car", 3)
    env = make_env("mountain_car", num_envs=6, seed=0)
    td = pop(env.reset())
    obs = td["observation"].view(3, 2, 2)
    expected = torch.stack([pop.to_module(i)(obs[i])[0] for i in range(3)])
    torch.testing.assert_close(td["action"].view(3, 2, 1), expected, atol=1e-4, rtol=1e-4)


def test_sampled_actions_are_seeded_and_clipped():
    params = population("hopper", 2).params
    obs = torch.randn(2, 11, generator=torch.Generator().manual_seed(0))

    def act(seed):
        generator = torch.Generator().manual_seed(seed)
        pop = PolicyPopulation(pop_spec, params, deterministic=False, generator=generator)
        return pop(TensorDict(observation=obs, batch_size=[2]))["action"]

    pop_spec = PolicySpec.for_env("hopper")

    assert torch.equal(act(0), act(0))
    assert not torch.equal(act(0), act(1))
    assert act(0).abs().max() <= 1


def test_single_policy_runs_in_torchrl_collector():
    pop = population("reacher", 1)
    collector = Collector(
        lambda: make_env("reacher", "speed", num_envs=2, seed=0),
        pop,
        frames_per_batch=20,
        total_frames=40,
        auto_register_policy_transforms=False,
    )
    batches = [batch for batch in collector]
    collector.shutdown()
    assert len(batches) == 2 and batches[0].numel() == 20
    obs = batches[0]["observation"].reshape(-1, 6)
    expected = pop.to_module(0)(obs)[0]
    torch.testing.assert_close(batches[0]["action"].reshape(-1, 2), expected, atol=1e-4, rtol=1e-4)


def test_for_env_of_any_env_from_specs_or_a_seeded_pilot(tmp_path, monkeypatch):
    from torchrl.envs import GymEnv

    from torchrl_opc.envs import make_env
    from torchrl_opc.modules.policy import pilot_bounds

    monkeypatch.chdir(tmp_path)  # MuJoCo's MUJOCO_LOG.TXT
    # Finite observation bounds come from the spec, no pilot.
    spec = PolicySpec.for_env("Pendulum-v1")
    assert (spec.obs_low, spec.obs_high, spec.action_dim) == (
        (-1.0, -1.0, -8.0),
        (1.0, 1.0, 8.0),
        1,
    )
    assert PolicySpec.for_env(make_env("Pendulum-v1", num_envs=2)) == spec
    # Unbounded observations: a seeded pilot, the same bounds every time, rounded outwards.
    env = make_env("hopper", num_envs=8, seed=3)
    low, high = pilot_bounds(env, action_dim=3)
    again = pilot_bounds(make_env("hopper", num_envs=8), action_dim=3)
    assert torch.equal(low, again[0]) and torch.equal(high, again[1])
    assert (low < high).all() and low[0] < 1.25 < high[0]
    spec = PolicySpec.for_env("Walker2d-v5")
    assert spec.obs_dim == 17 and spec.action_dim == 6 and spec is PolicySpec.for_env("Walker2d-v5")
    # What is refused, and why.
    with pytest.raises(ValueError, match=r"act in \[-1, 1\]"):
        PolicySpec.for_env(GymEnv("Pendulum-v1"))  # bounds [-2, 2]: make_env maps them
    with pytest.raises(TypeError, match="discrete"):
        PolicySpec.for_env(GymEnv("CartPole-v1"))
    with pytest.raises(TypeError, match="env name or a torchrl EnvBase"):
        PolicySpec.for_env(3)


def test_a_population_moves_and_round_trips_its_state():
    pop = population("reacher", 3)
    obs = torch.randn(3, 4, 6)
    as_double = population("reacher", 3).to(torch.float64)
    assert as_double.params.dtype == torch.float64
    torch.testing.assert_close(as_double.mean_action(obs.double()).float(), pop.mean_action(obs))
    state = pop.state_dict()
    assert torch.equal(state["params"], pop.params)
    other = population("reacher", 3, seed=9)
    other.load_state_dict(state)
    assert torch.equal(other.params, pop.params)
    params = pop.params.clone().requires_grad_(True)
    PolicyPopulation(pop.policy_spec, params).log_prob(obs, torch.zeros(3, 4, 2)).sum().backward()
    assert params.grad is not None  # held as given: gradients reach the caller's tensor
