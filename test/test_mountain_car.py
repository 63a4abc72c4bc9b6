import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from torchrl_opc.envs import make_env
from torchrl_opc.envs.mountain_car import (
    MAX_STEPS,
    OBSERVATION_HIGH,
    OBSERVATION_LOW,
    TASK_REWARDS,
    MountainCarEnv,
)

TASKS = [None, "standard", "left", "height", "speed"]


def bits(x) -> np.ndarray:
    """Float32 values as their raw bits, for bitwise comparisons."""
    return np.asarray(x, dtype=np.float32).view(np.int32)


def reset_to(env: MountainCarEnv, state) -> TensorDict:
    state = torch.as_tensor(np.asarray(state), dtype=torch.float64)
    return env.reset(TensorDict(state=state, batch_size=env.batch_size), set_state=True)


def step(env: MountainCarEnv, td: TensorDict, action) -> TensorDict:
    td["action"] = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(-1, 1)
    return env.step(td)


def constant_policy(value: float, n: int):
    def policy(td):
        return td.set("action", torch.full((n, 1), value))

    return policy


def random_actions(obs, rng):
    return rng.normal(0.0, 1.5, size=(len(obs), 1))  # many outside [-1, 1]


def bang_bang(obs, rng):
    return np.sign(obs[:, 1:]) * rng.uniform(0.3, 1.6, size=(len(obs), 1))


@pytest.mark.parametrize("task", TASKS)
def test_check_env_specs(task):
    env = MountainCarEnv(task, num_envs=4)
    check_env_specs(env, seed=0, break_when_any_done="both")
    assert env.batch_size == torch.Size([4])
    assert env.observation_spec["observation"].dtype == torch.float32
    assert env.MAX_STEPS == MAX_STEPS == 999
    assert env.OBSERVATION_LOW == OBSERVATION_LOW == (-1.2, -0.07)
    assert env.OBSERVATION_HIGH == OBSERVATION_HIGH == (0.6, 0.07)


def test_make_env():
    env = make_env("mountain_car", "height", num_envs=3, seed=0)
    assert isinstance(env, MountainCarEnv)
    check_env_specs(env)


@pytest.mark.parametrize(
    ("seeds", "policy"),
    [(range(0, 4), random_actions), (range(4, 10), bang_bang)],
    ids=["random-truncates", "bang-bang-terminates"],
)
def test_matches_gymnasium(seeds, policy):
    gym_envs = [gym.make("MountainCarContinuous-v0") for _ in seeds]
    states, first_obs = [], []
    for gym_env, seed in zip(gym_envs, seeds, strict=True):
        obs, _ = gym_env.reset(seed=seed)
        states.append(gym_env.unwrapped.state.copy())
        first_obs.append(obs)
    env = MountainCarEnv("standard", num_envs=len(gym_envs))
    td = reset_to(env, np.stack(states))
    assert (bits(td["observation"]) == bits(np.stack(first_obs))).all()

    rng = np.random.default_rng(0)
    ended = [None] * len(gym_envs)
    for t in range(MAX_STEPS):
        action = policy(td["observation"].numpy(), rng).astype(np.float32)
        nxt = step(env, td, action)["next"]
        for i, gym_env in enumerate(gym_envs):
            if ended[i] is not None:
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                obs, reward, terminated, truncated, _ = gym_env.step(action[i])
            assert (bits(nxt["observation"][i]) == bits(obs)).all(), (i, t)
            assert bits(nxt["reward"][i, 0]) == bits(reward), (i, t)
            assert nxt["terminated"][i, 0].item() == terminated, (i, t)
            assert nxt["truncated"][i, 0].item() == truncated, (i, t)
            assert nxt["done"][i, 0].item() == (terminated or truncated), (i, t)
            if terminated or truncated:
                ended[i] = (t, terminated, reward)
        td = step_mdp(td)
        if all(e is not None for e in ended):
            break
    if policy is random_actions:
        assert all(e[0] == MAX_STEPS - 1 and not e[1] for e in ended)
    else:
        assert all(e[1] and e[0] < MAX_STEPS - 1 and e[2] > 99.0 for e in ended)


def test_done_slots_stay_frozen():
    env = MountainCarEnv("speed", num_envs=2)
    td = reset_to(env, [[0.44, 0.07], [-0.5, 0.0]])  # slot 0 reaches the goal at once
    td = step(env, td, [1.0, 1.0])
    assert td["next", "terminated"].squeeze(-1).tolist() == [True, False]
    frozen_obs = td["next", "observation"][0].clone()
    for _ in range(5):
        td = step(env, step_mdp(td), [1.0, 1.0])
        assert torch.equal(td["next", "observation"][0], frozen_obs)
        assert td["next", "reward"][0].item() == 0.0
        assert td["next", "done"].squeeze(-1).tolist() == [True, False]
        assert td["next", "reward"][1].item() > 0.0
    assert torch.equal(env.state[0].float(), frozen_obs)


def test_partial_reset():
    env = MountainCarEnv("standard", num_envs=3)
    _ = env.set_seed(1)
    td = reset_to(env, [[0.44, 0.07], [-0.5, 0.0], [-0.5, 0.0]])
    td = step_mdp(step(env, td, [1.0, 1.0, -1.0]))
    assert td["done"].squeeze(-1).tolist() == [True, False, False]
    kept = td["observation"][1:].clone()
    td["_reset"] = td["done"].clone()
    td = env.reset(td)
    assert not td["done"].any()
    position, velocity = td["observation"][0].tolist()
    assert -0.6 <= position <= -0.4 and velocity == 0.0
    assert torch.equal(td["observation"][1:], kept)
    # given states go only to the slots selected by "_reset"
    td["state"] = torch.tensor([[0.0, 0.0], [0.1, 0.01], [0.2, 0.02]], dtype=torch.float64)
    td["_reset"] = torch.tensor([[False], [True], [False]])
    td = env.reset(td, set_state=True)
    assert td["observation"][1].tolist() == pytest.approx([0.1, 0.01])
    assert torch.equal(td["observation"][2], kept[1])
    assert torch.equal(env.state[2].float(), kept[1])
    # a rollout that does not stop at done resets done slots itself
    td = reset_to(env, [[0.44, 0.07], [-0.5, 0.0], [-0.5, 0.0]])
    rollout = env.rollout(
        4,
        tensordict=td,
        auto_reset=False,
        break_when_any_done=False,
        policy=constant_policy(1.0, 3),
    )
    assert rollout["next", "terminated"][0].squeeze(-1).tolist() == [True, False, False, False]
    assert -0.6 <= rollout["observation"][0, 1, 0].item() <= -0.4


def test_truncation_after_max_steps():
    env = MountainCarEnv(None, num_envs=2)
    td = env.reset()
    for t in range(MAX_STEPS):
        td = step(env, td, [0.0, 0.0])  # no force: the cars never leave the valley
        assert td["next", "truncated"].all().item() == (t == MAX_STEPS - 1)
        assert not td["next", "terminated"].any()
        assert (td["next", "reward"] == 0).all()
        td = step_mdp(td)


def test_seeding_reproducible():
    def run(seed):
        env = MountainCarEnv("height", num_envs=5)
        _ = env.set_seed(seed)
        torch.manual_seed(123)  # the random policy of rollout
        return env.rollout(20, break_when_any_done=False)

    a, b, c = run(0), run(0), run(1)
    assert torch.equal(a["observation"], b["observation"])
    assert torch.equal(a["next", "reward"], b["next", "reward"])
    assert not torch.equal(a["observation"][:, 0], c["observation"][:, 0])
    first = a["observation"][:, 0]
    assert ((first[:, 0] >= -0.6) & (first[:, 0] <= -0.4)).all()
    assert (first[:, 1] == 0).all()


def transitions(obs, next_obs, action, terminated=None):
    next_obs = torch.tensor(next_obs, dtype=torch.float32)
    if terminated is None:
        terminated = [False] * len(next_obs)
    visited = torch.tensor([o[0] for o in obs]).reshape(-1, 1) <= -1.1
    return TensorDict(
        {
            "observation": torch.tensor(obs, dtype=torch.float32),
            "left_visited": visited,
            "action": torch.tensor(action, dtype=torch.float32).reshape(-1, 1),
            "next": {
                "observation": next_obs,
                "left_visited": visited | (next_obs[:, :1] <= -1.1),
                "terminated": torch.tensor(terminated).reshape(-1, 1),
            },
        },
        batch_size=[len(next_obs)],
    )


def test_task_rewards_by_formula():
    obs = [[-1.05, -0.06], [-1.15, -0.01], [-1.15, 0.02], [-1.0, -0.05], [0.4, 0.06]]
    nxt = [[-1.15, -0.05], [-1.18, -0.0], [-1.05, 0.03], [-1.1, -0.05], [0.46, 0.06]]
    act = [0.5, -2.0, 1.0, 0.0, 0.3]
    term = [False, False, False, False, True]
    td = transitions(obs, nxt, act, term)
    cost = [0.1 * np.float32(a) ** 2 for a in act]
    expected = {
        # +100 only on first reaching the left goal (rows 0 and 3): staying or leaving pays nothing
        "left": [100 - cost[0], -cost[1], -cost[2], 100 - cost[3], -cost[4]],
        "standard": [-cost[0], -cost[1], -cost[2], -cost[3], 100 - cost[4]],
        "speed": [np.float32(v) ** 2 for _, v in nxt],
    }
    for task, values in expected.items():
        reward = TASK_REWARDS[task](td)
        assert reward.shape == (5, 1) and reward.dtype == torch.float32
        torch.testing.assert_close(reward[:, 0], torch.tensor(values, dtype=torch.float32))

    positions = [-math.pi / 6, 0.5, -1.2, 0.0, -0.3]  # heights 0.1, ~1.0, ~0.76, 0.55, ~0.19
    td = transitions([[0.0, 0.0]] * 5, [[p, 0.0] for p in positions], [0.0] * 5)
    heights = [math.sin(3 * np.float32(p)) * 0.45 + 0.55 for p in positions]
    expected = [h**2 if h >= 0.2 else 0.0 for h in heights]
    assert expected[0] == 0.0 and expected[-1] == 0.0 and all(expected[1:4])
    torch.testing.assert_close(
        TASK_REWARDS["height"](td)[:, 0], torch.tensor(expected, dtype=torch.float32)
    )


@pytest.mark.parametrize("task", TASKS[1:])
def test_env_reward_equals_task_reward_of_stored_rollout(task):
    env = MountainCarEnv(task, num_envs=3)
    td = reset_to(env, [[-1.0, -0.06], [0.3, 0.05], [-0.5, 0.0]])
    rollout = env.rollout(
        50,
        tensordict=td,
        auto_reset=False,
        policy=constant_policy(1.2, 3),
    )
    assert torch.equal(TASK_REWARDS[task](rollout), rollout["next", "reward"])
    assert rollout["next", "done"].any()  # the rollout ran until slot 1 reached the goal
    if task in ("standard", "left"):  # slot 1 reaches the right goal, slot 0 enters the left one
        assert (rollout["next", "reward"] > 50).sum() == 1


def test_unknown_task_raises():
    with pytest.raises(ValueError, match="standard"):
        MountainCarEnv("fly")
    with pytest.raises(ValueError):
        make_env("mountain_car", "fly")


def test_random_policies_score_on_every_task():
    """Random linear and bang-bang policies do not all score zero on any task."""
    gen = torch.Generator().manual_seed(0)
    n = 64
    weights = torch.randn(n, 2, generator=gen) * torch.tensor([1.0, 30.0])
    bias = torch.randn(n, generator=gen) * 0.5
    bang = torch.arange(n) % 2 == 0

    def policy(td):
        position, velocity = td["observation"].unbind(-1)
        pre = weights[:, 0] * (position + 0.5) + weights[:, 1] * velocity + bias
        return td.set("action", torch.where(bang, torch.sign(pre), torch.tanh(pre)).unsqueeze(-1))

    for task in TASKS[1:]:
        env = MountainCarEnv(task, num_envs=n)
        _ = env.set_seed(0)
        rollout = env.rollout(MAX_STEPS, policy=policy, break_when_any_done=False)
        reward = rollout["next", "reward"][..., 0]
        if task in ("standard", "left"):
            assert (reward > 50).any(), task  # some policy reaches the goal
        else:
            assert (reward.sum(-1) > 0).any(), task


def test_left_goal_is_paid_once_per_episode():
    """Random policies that swing in and out of the left goal are paid +100 only once."""
    from torchrl_opc.modules import PolicyPopulation, PolicySpec

    spec = PolicySpec.for_env("mountain_car")
    pop = PolicyPopulation.uniform(spec, 64, generator=torch.Generator().manual_seed(0))
    env = MountainCarEnv("left", num_envs=64)
    _ = env.set_seed(0)
    rollout = env.rollout(MAX_STEPS, policy=pop, break_when_any_done=False)  # auto-resets
    done = rollout["next", "done"][..., 0].long()
    first_episode = (done.cumsum(-1) - done) == 0
    position = rollout["next", "observation"][..., 0]
    entered = (rollout["observation"][..., 0] > -1.1) & (position <= -1.1)
    entries = (entered & first_episode).sum(-1)
    paid = ((rollout["next", "reward"][..., 0] > 50) & first_episode).sum(-1)
    assert entries.max() >= 2  # some cars re-entered the goal region
    assert torch.equal(paid, (entries > 0).long())
