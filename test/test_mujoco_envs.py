"""Tests of the batched MuJoCo envs (Reacher, Hopper) against gymnasium and the env contract."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from torchrl_opc.envs import TASKS, make_env, task_reward
from torchrl_opc.envs.hopper import HopperEnv
from torchrl_opc.envs.reacher import ReacherEnv, fingertip_kinematics, polar_velocity

ENVS = {"reacher": ReacherEnv, "hopper": HopperEnv}
GYM_IDS = {"reacher": "Reacher-v5", "hopper": "Hopper-v5"}
# gymnasium's Reacher-v5 observation entries that ReacherEnv keeps (no target).
REACHER_OBS = [0, 1, 2, 3, 6, 7]


def gym_envs(name: str, n: int, seed: int) -> list:
    """``n`` gymnasium envs reset with different seeds."""
    envs = [gym.make(GYM_IDS[name]).unwrapped for _ in range(n)]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    return envs


def start_from(env, envs: list) -> TensorDict:
    """Reset ``env``'s slots to the gymnasium envs' current states."""
    qpos = torch.tensor(np.stack([e.data.qpos for e in envs]))
    qvel = torch.tensor(np.stack([e.data.qvel for e in envs]))
    return env.reset(TensorDict(qpos=qpos, qvel=qvel, batch_size=[len(envs)]), set_state=True)


def mlp_population(num: int, obs_low, obs_high, act_dim: int, seed: int):
    """The paper's random policies: 2x32 ELU MLPs, tanh output, weights U(-2.5, 2.5)."""
    gen = torch.Generator().manual_seed(seed)
    dims = [len(obs_low), 32, 32, act_dim]
    layers = [
        (
            torch.rand(num, out, inp, generator=gen) * 5 - 2.5,
            torch.rand(num, out, generator=gen) * 5 - 2.5,
        )
        for inp, out in zip(dims[:-1], dims[1:], strict=True)
    ]
    low, high = torch.tensor(obs_low), torch.tensor(obs_high)

    def policy(td: TensorDict) -> TensorDict:
        x = (td["observation"] - (high + low) / 2) / ((high - low) / 2)
        for i, (w, b) in enumerate(layers):
            x = torch.einsum("moi,mi->mo", w, x) + b
            x = torch.tanh(x) if i == len(layers) - 1 else torch.nn.functional.elu(x)
        return td.set("action", x)

    return policy


def collect(env, policy, steps: int) -> TensorDict:
    """One episode per slot from a reset, ``[N, steps]``: done slots stay frozen (no auto-reset)."""
    td, out = env.reset(), []
    for _ in range(steps):
        td = env.step(policy(td))
        out.append(td)
        td = step_mdp(td)
    return torch.stack(out, 1)


@pytest.mark.parametrize(
    "name, task", [(n, t) for n in ENVS for t in (None, *TASKS[n])], ids=lambda x: str(x)
)
def test_check_env_specs(name, task):
    env = make_env(name, task, num_envs=3, seed=0)
    check_env_specs(env, seed=0)
    assert isinstance(env, ENVS[name])
    assert env.batch_size == torch.Size([3])


@pytest.mark.parametrize("cls", ENVS.values())
def test_unknown_task_raises(cls):
    with pytest.raises(ValueError, match="expected None"):
        cls("fly")
    with pytest.raises(ValueError):
        make_env(cls.ENV_NAME, "fly")


@pytest.mark.parametrize("name", ENVS)
def test_seed_gives_same_initial_states(name):
    a, b = make_env(name, num_envs=4, seed=7), make_env(name, num_envs=4, seed=7)
    a.reset(), b.reset()
    np.testing.assert_array_equal(a.qpos, b.qpos)
    np.testing.assert_array_equal(a.qvel, b.qvel)
    c = make_env(name, num_envs=4, seed=8)
    c.reset()
    assert not np.array_equal(a.qpos, c.qpos)
    # Slots differ from one another, and each is a gymnasium-like initial state.
    assert len(np.unique(a.qpos[:, 0])) == 4
    assert np.abs(a.qvel).max() <= 0.005


def test_reacher_matches_gymnasium_bitwise():
    envs = gym_envs("reacher", 3, seed=10)
    env = ReacherEnv("speed", num_envs=3, num_threads=2)
    td = start_from(env, envs)
    gen = np.random.default_rng(0)
    for t in range(ReacherEnv.MAX_STEPS):
        action = gen.uniform(-1.3, 1.3, (3, 2)).astype(np.float32)  # some out of range
        td["action"] = torch.from_numpy(action)
        td = env.step(td)
        for i, e in enumerate(envs):
            obs, *_ = e.step(action[i])
            assert np.array_equal(env.qpos[i], e.data.qpos)
            assert np.array_equal(env.qvel[i], e.data.qvel)
            assert torch.equal(
                td["next", "observation"][i], torch.from_numpy(obs[REACHER_OBS].astype(np.float32))
            )
        assert td["next", "truncated"].all() == (t == ReacherEnv.MAX_STEPS - 1)
        assert not td["next", "terminated"].any()
        td = td["next"]


def test_hopper_matches_gymnasium_bitwise():
    num = 3
    envs = gym_envs("hopper", num, seed=20)
    env = HopperEnv("standard", num_envs=num, num_threads=2)
    td = start_from(env, envs)
    gen = np.random.default_rng(1)
    alive = np.ones(num, dtype=bool)
    lengths = np.zeros(num, dtype=int)
    for _ in range(HopperEnv.MAX_STEPS):
        # Gentle actions keep the hoppers up for a while, one slot is wilder.
        action = (gen.uniform(-1, 1, (num, 3)) * [[0.2], [0.5], [1.5]]).astype(np.float32)
        td["action"] = torch.from_numpy(action)
        td = env.step(td)
        for i in np.flatnonzero(alive):
            obs, reward, terminated, truncated, info = envs[i].step(action[i])
            assert np.array_equal(env.qpos[i], envs[i].data.qpos)
            assert np.array_equal(env.qvel[i], envs[i].data.qvel)
            nxt = td["next"][i]
            assert torch.equal(nxt["observation"], torch.from_numpy(obs.astype(np.float32)))
            assert nxt["x_velocity"].item() == np.float32(info["x_velocity"])
            assert nxt["terminated"].item() == terminated
            assert nxt["reward"].item() == pytest.approx(reward, abs=1e-5)
            lengths[i] += 1
            alive[i] = not terminated
        if not alive.any():
            break
    assert not alive.any(), "every hopper should fall within 1000 steps"
    assert lengths.min() > 1 and len(set(lengths)) > 1


def test_fingertip_kinematics_match_mujoco():
    env = ReacherEnv(num_envs=8, num_threads=1)
    env.set_seed(0)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(10):
        td["action"] = torch.rand(8, 2, generator=gen) * 2 - 1
        td = env.step(td)["next"]
    qpos, qvel = env.qpos, env.qvel
    exact = torch.tensor(
        np.concatenate([np.cos(qpos[:, :2]), np.sin(qpos[:, :2]), qvel[:, :2]], axis=1)
    )
    position, velocity = fingertip_kinematics(exact)
    data = mujoco.MjData(env.model)
    tip, base = env.model.body("fingertip").id, env.model.body("body0").id
    for i in range(8):
        data.qpos[:], data.qvel[:] = qpos[i], qvel[i]
        mujoco.mj_forward(env.model, data)
        spatial = np.zeros(6)
        mujoco.mj_objectVelocity(env.model, data, mujoco.mjtObj.mjOBJ_BODY, tip, spatial, 0)
        np.testing.assert_allclose(
            position[i].numpy(), data.xpos[tip, :2] - data.xpos[base, :2], atol=1e-12
        )
        np.testing.assert_allclose(velocity[i].numpy(), spatial[3:5], atol=1e-10)
        assert abs(spatial[5]) < 1e-12  # planar arm
    # The float32 observation gives the same kinematics to float32 precision.
    _, velocity32 = fingertip_kinematics(td["observation"])
    np.testing.assert_allclose(velocity32.numpy(), velocity.numpy(), rtol=1e-5, atol=1e-5)
    speed, radial, tangential = polar_velocity(exact)
    torch.testing.assert_close(speed.square(), radial.square() + tangential.square())


@pytest.mark.parametrize("name", ENVS)
def test_done_slots_are_frozen(name):
    env = make_env(name, TASKS[name][0], num_envs=6, seed=3)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    done_before = torch.zeros(6, 1, dtype=torch.bool)
    frozen_obs = None
    for _ in range(env.MAX_STEPS + 5):
        qpos = env.qpos
        td["action"] = torch.rand(6, env.action_dim, generator=gen) * 2 - 1
        td = env.step(td)
        nxt = td["next"]
        if done_before.any():
            idx = done_before[:, 0].numpy()
            np.testing.assert_array_equal(env.qpos[idx], qpos[idx])
            assert torch.equal(nxt["observation"][idx], td["observation"][idx])
            assert (nxt["reward"][idx] == 0).all()
            assert nxt["done"][idx].all()
            frozen_obs = nxt["observation"][idx]
        done_before = nxt["done"].clone()
        td = nxt
    assert td["done"].all() and frozen_obs is not None


def test_partial_reset():
    env = make_env("hopper", "standstill", num_envs=6, seed=4)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    while td["done"].sum() < 2:
        td["action"] = torch.rand(6, 3, generator=gen) * 2 - 1
        td = env.step(td)["next"]
    done = td["done"][:, 0].clone()
    qpos = env.qpos
    td["_reset"] = done.unsqueeze(-1)
    td = env.reset(td)
    assert not td["done"].any()  # reset slots restart, live slots were not done
    keep = (~done).numpy()
    np.testing.assert_array_equal(env.qpos[keep], qpos[keep])
    assert not np.array_equal(env.qpos[done.numpy()], qpos[done.numpy()])
    # The reset slots are back at gymnasium's initial states.
    np.testing.assert_allclose(env.qpos[done.numpy(), 1], 1.25, atol=5e-3)

    # Reacher: reset half of the truncated slots; the others stay frozen and done.
    env = make_env("reacher", "radial", num_envs=4, seed=0)
    td = env.rollout(50, break_when_any_done=False)[:, -1]["next"]
    assert td["truncated"].all()
    td["_reset"] = torch.tensor([[True], [False], [True], [False]])
    td = env.reset(td)
    assert td["done"][:, 0].tolist() == [False, True, False, True]
    for t in range(50):
        td["action"] = torch.zeros(4, 2)
        td = env.step(td)["next"]
        assert td["truncated"][:, 0].tolist() == [t == 49, True, t == 49, True]


@pytest.mark.parametrize("name", ENVS)
def test_rewards_recomputable_from_stored_trajectory(name):
    for task in TASKS[name]:
        env = make_env(name, task, num_envs=4, seed=5)
        policy = mlp_population(4, env.OBSERVATION_LOW, env.OBSERVATION_HIGH, env.action_dim, 0)
        rollout = collect(env, policy, 60)
        valid = ~rollout["done"]  # steps taken from a live state
        torch.testing.assert_close(
            task_reward(name, task, rollout) * valid, rollout["next", "reward"]
        )
        if name == "hopper":
            assert not valid.all()  # frozen steps, paid 0, were seen


def test_hopper_standard_reward_on_terminal_step():
    env = make_env("hopper", "standard", num_envs=4, seed=6)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    while not td["done"].any():
        td["action"] = torch.rand(4, 3, generator=gen) * 2 - 1
        td = env.step(td)
        nxt = td["next"]
        ctrl = 1e-3 * td["action"].double().square().sum(-1, keepdim=True)
        expected = (~nxt["terminated"]).double() + nxt["x_velocity"].double() - ctrl
        torch.testing.assert_close(nxt["reward"], expected.float())
        td = nxt


@pytest.mark.parametrize("name, steps", [("reacher", 50), ("hopper", 150)])
def test_random_policies_score_on_every_task(name, steps):
    num = 300
    env = make_env(name, num_envs=num, seed=0)
    policy = mlp_population(num, env.OBSERVATION_LOW, env.OBSERVATION_HIGH, env.action_dim, 0)
    rollout = collect(env, policy, steps)  # Hopper: the first 150 steps of each episode
    valid = ~rollout["done"]
    assert (rollout["next", "reward"] == 0).all()  # reward-free
    for task in TASKS[name]:
        returns = (task_reward(name, task, rollout) * valid).sum((1, 2))
        scoring = (returns != 0).float().mean().item()
        assert 0.05 < scoring, (task, scoring)
        if task != "standard":  # binary tasks: nobody always meets the condition
            assert (returns < valid.sum((1, 2))).float().mean() > 0.5, task


def test_outputs_do_not_alias_env_state():
    env = make_env("hopper", num_envs=2, seed=0)
    td = env.reset()
    td["action"] = torch.ones(2, 3)
    first = env.step(td)["next"]
    kept = first.clone()
    second = env.step(step_mdp(td).set("action", -torch.ones(2, 3)))["next"]
    assert (first == kept).all()
    assert not torch.equal(first["observation"], second["observation"])


def test_hopper_truncates_at_max_steps():
    env = make_env("hopper", "standard", num_envs=2, seed=0)
    td = env.reset()
    env._steps[:] = HopperEnv.MAX_STEPS - 1  # as if 999 healthy steps had been taken
    td = env.step(td.set("action", torch.zeros(2, 3)))["next"]
    assert td["truncated"].all() and not td["terminated"].any() and td["done"].all()
    assert (td["reward"] > 0.5).all()  # healthy on the last step
