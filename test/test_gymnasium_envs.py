"""Any Gymnasium env through ``make_env``: MuJoCo bodies bitwise against Gymnasium, the fallback,
the task registry and the refusals."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from torchrl_opc.envs import (
    ENV_CLASSES,
    TASKS,
    GymnasiumMujocoEnv,
    SerialFallbackEnv,
    check_env_name,
    make_env,
    register_env,
    register_task,
    task_reward,
)

ASSETS = os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets")


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    """MuJoCo writes compiler warnings (HalfCheetah's ``settotalmass``) to ./MUJOCO_LOG.TXT."""
    monkeypatch.chdir(tmp_path)


def start_from_gymnasium(env, gym_id: str, seed: int, **gym_kwargs):
    """Gymnasium envs reset with seeds ``seed + i``, and ``env`` reset to their states."""
    envs = [gym.make(gym_id, **gym_kwargs).unwrapped for _ in range(env.batch_size[0])]
    for i, e in enumerate(envs):
        e.reset(seed=seed + i)
    qpos = torch.tensor(np.stack([e.data.qpos for e in envs]))
    qvel = torch.tensor(np.stack([e.data.qvel for e in envs]))
    td = env.reset(TensorDict(qpos=qpos, qvel=qvel, batch_size=[len(envs)]), set_state=True)
    for i, e in enumerate(envs):
        assert torch.equal(td["observation"][i], torch.from_numpy(e._get_obs().astype(np.float32)))
    return envs, td


def assert_matches_gymnasium(env, envs, td, scales, seed, steps=None):
    """Step ``env`` and the Gymnasium envs with the same actions; every number bitwise equal."""
    num, info_keys = len(envs), env.INFO_KEYS
    gen = np.random.default_rng(seed)
    alive, lengths = np.ones(num, dtype=bool), np.zeros(num, dtype=int)
    low, high = env.ACTION_LOW, env.ACTION_HIGH
    for _ in range(steps or env.MAX_STEPS):
        action = (gen.uniform(-1, 1, (num, env.action_dim)) * scales[:, None]).astype(np.float32)
        td["action"] = torch.from_numpy(action)
        td = env.step(td)
        for i in np.flatnonzero(alive):
            gym_action = (
                action[i] if env._unit_actions else low + (action[i] + 1) * ((high - low) / 2)
            )
            obs, reward, terminated, _, info = envs[i].step(gym_action)
            assert np.array_equal(env.qpos[i], envs[i].data.qpos)
            assert np.array_equal(env.qvel[i], envs[i].data.qvel)
            nxt = td["next"][i]
            assert torch.equal(nxt["observation"], torch.from_numpy(obs.astype(np.float32)))
            assert nxt["reward"].item() == np.float32(reward) == nxt["env_reward"].item()
            assert nxt["terminated"].item() == terminated
            for key in info_keys:
                assert nxt[key].item() == np.float32(info[key]), key
            lengths[i] += 1
            alive[i] = not terminated
        td = step_mdp(td)
        if not alive.any():
            break
    return lengths, td


def test_half_cheetah_matches_gymnasium_bitwise_over_whole_episodes():
    env = make_env("HalfCheetah-v5", "standard", num_envs=3, num_threads=2)
    env.chunk_size = 2  # two batch calls per step
    envs, td = start_from_gymnasium(env, "HalfCheetah-v5", seed=30)
    lengths, td = assert_matches_gymnasium(env, envs, td, np.array([0.3, 1.0, 1.5]), seed=0)
    assert (lengths == 1000).all() and td["truncated"].all() and not td["terminated"].any()


def test_walker_matches_gymnasium_bitwise_until_every_walker_falls():
    env = make_env("Walker2d-v5", "standard", num_envs=3, num_threads=2)
    envs, td = start_from_gymnasium(env, "Walker2d-v5", seed=40)
    lengths, _ = assert_matches_gymnasium(env, envs, td, np.array([0.05, 0.3, 1.0]), seed=1)
    assert lengths.max() < 1000 and len(set(lengths)) == 3  # all fell, at different times


def test_ant_matches_gymnasium_bitwise_contact_forces_included():
    env = make_env("Ant-v5", "standard", num_envs=2, num_threads=2)
    assert env.obs_dim == 105  # 27 positions and velocities, 78 contact forces (cfrc_ext)
    envs, td = start_from_gymnasium(env, "Ant-v5", seed=50)
    lengths, _ = assert_matches_gymnasium(env, envs, td, np.array([0.2, 1.0]), seed=2, steps=300)
    assert lengths.min() > 50


def test_own_mjcf_body_and_scaled_actions_match_gymnasium(tmp_path):
    # A user's own body: HalfCheetah's MJCF with heavier gravity, registered with an XML path.
    with open(os.path.join(ASSETS, "half_cheetah.xml")) as f:
        xml = f.read().replace('gravity="0 0 -9.81"', 'gravity="0 0 -12"')
    assert 'gravity="0 0 -12"' in xml
    path = tmp_path / "heavy_cheetah.xml"
    path.write_text(xml)
    gym.register(
        "OPCTestHeavyCheetah-v0",
        entry_point="gymnasium.envs.mujoco.half_cheetah_v5:HalfCheetahEnv",
        kwargs={"xml_file": str(path)},
        max_episode_steps=40,
    )
    env = make_env("OPCTestHeavyCheetah-v0", "standard", num_envs=2, num_threads=1)
    assert env.MAX_STEPS == 40 and env.model.opt.gravity[2] == -12
    envs, td = start_from_gymnasium(env, "OPCTestHeavyCheetah-v0", seed=0)
    lengths, td = assert_matches_gymnasium(env, envs, td, np.array([1.0, 1.0]), seed=3)
    assert (lengths == 40).all() and td["truncated"].all()
    # InvertedPendulum acts in [-3, 3]: the policies' [-1, 1] is mapped onto it.
    env = make_env("InvertedPendulum-v5", "standard", num_envs=2, num_threads=1)
    assert not env._unit_actions and env.action_spec.space.high.max() == 1
    envs, td = start_from_gymnasium(env, "InvertedPendulum-v5", seed=0)
    lengths, _ = assert_matches_gymnasium(env, envs, td, np.array([0.1, 1.0]), seed=4)
    assert lengths.min() >= 1


@pytest.mark.parametrize("name", ["HalfCheetah-v5", "Pendulum-v1"])
def test_check_env_specs_and_classes(name):
    env = make_env(name, "standard", num_envs=3, seed=0)
    check_env_specs(env, seed=0)
    base = GymnasiumMujocoEnv if name == "HalfCheetah-v5" else SerialFallbackEnv
    assert isinstance(env, ENV_CLASSES[name]) and issubclass(ENV_CLASSES[name], base)
    assert env.max_steps == ENV_CLASSES[name].MAX_STEPS == gym.spec(name).max_episode_steps
    assert TASKS[name][0] == "standard" and check_env_name(name) == name


@pytest.mark.parametrize("name", ["Walker2d-v5", "Pendulum-v1"])
def test_per_slot_seeds_and_gymnasium_initial_states(name):
    env = make_env(name, num_envs=3, seed=0)
    td = env.reset(seeds=[7, 8, 7])
    one = make_env(name, num_envs=1, seed=7).reset()
    assert torch.equal(td["observation"][0], one["observation"][0])
    assert torch.equal(td["observation"][2], one["observation"][0])
    assert not torch.equal(td["observation"][1], one["observation"][0])
    again = make_env(name, num_envs=3, seed=0).reset()
    assert torch.equal(
        again["observation"], make_env(name, num_envs=3, seed=0).reset()["observation"]
    )
    if name == "Walker2d-v5":  # each initial state is Gymnasium's reset(seed=s), s from the seed
        s = int(torch.randint(0, 2**62, (1,), generator=torch.Generator().manual_seed(7)))
        obs, _ = gym.make(name).reset(seed=s)
        assert torch.equal(one["observation"][0], torch.from_numpy(obs.astype(np.float32)))


def test_walker_done_slots_frozen_partial_reset_and_rewards_recomputable():
    register_task(
        "Walker2d-v5",
        "test_fast",
        lambda td: (td["next", "x_velocity"] > 0.5).float(),
        keys=["x_velocity"],
    )
    env = make_env("Walker2d-v5", "test_fast", num_envs=4, seed=1, num_threads=1)
    gen = torch.Generator().manual_seed(0)
    td, steps = env.reset(), []
    while not td["done"].all():
        qpos = env.qpos
        td["action"] = torch.rand(4, 6, generator=gen) * 2 - 1
        td = env.step(td)
        done = td["done"][:, 0].numpy()
        np.testing.assert_array_equal(env.qpos[done], qpos[done])  # frozen: no physics
        assert (td["next", "reward"][done] == 0).all() and (
            td["next", "x_velocity"][done] == 0
        ).all()
        steps.append(td)
        td = step_mdp(td)
    rollout = torch.stack(steps, 1)
    valid = ~rollout["done"]
    assert not valid.all()
    for task in ("test_fast", "standard"):
        torch.testing.assert_close(
            task_reward("Walker2d-v5", task, rollout) * valid,
            rollout["next", "reward"] * valid
            if task == "test_fast"
            else rollout["next", "env_reward"],
            rtol=0,
            atol=0,
        )
    td["_reset"] = torch.tensor([[True], [False], [True], [False]])
    td = env.reset(td)
    assert td["done"][:, 0].tolist() == [False, True, False, True]
    with pytest.raises(ValueError, match="do not hold"):
        task_reward("Walker2d-v5", "test_fast", rollout.exclude(("next", "x_velocity")))


def test_fallback_is_torchrl_gymenv_step_for_step_and_frozen_after_truncation():
    register_env("opc_test_pendulum", lambda: GymEnv("Pendulum-v1"), max_steps=20)
    env = make_env("opc_test_pendulum", "standard", num_envs=2, seed=3)
    td = env.reset()
    refs = []
    gen = torch.Generator().manual_seed(3)  # the slots' envs are seeded from the env's seed
    seeds = torch.randint(0, 2**62, (2,), generator=gen).tolist()
    for seed in seeds:
        ref = GymEnv("Pendulum-v1")
        ref.set_seed(seed)
        refs.append(ref)
    ref_td = [ref.reset() for ref in refs]
    for i in range(2):
        assert torch.equal(td["observation"][i], ref_td[i]["observation"])
    gen = torch.Generator().manual_seed(0)
    for t in range(25):
        td["action"] = torch.rand(2, 1, generator=gen) * 2 - 1
        td = env.step(td)
        if t < 20:
            for i, ref in enumerate(refs):
                action = -2 + (td["action"][i] + 1) * 2  # [-1, 1] mapped onto [-2, 2]
                out = ref.step(ref_td[i].set("action", action))["next"]
                assert torch.equal(td["next", "observation"][i], out["observation"])
                assert td["next", "reward"][i].item() == out["reward"].item()
                ref_td[i] = out
        assert td["next", "truncated"].all() == (t >= 19)
        if t >= 20:  # frozen
            assert torch.equal(td["next", "observation"], td["observation"])
            assert (td["next", "reward"] == 0).all()
        td = step_mdp(td)


class _ImageEnv(gym.Env):
    def __init__(self, **kwargs):
        del kwargs

    observation_space = gym.spaces.Box(0, 255, (8, 8, 3), np.uint8)
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)


class _UnboundedEnv(gym.Env):
    def __init__(self, **kwargs):
        del kwargs

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)


def test_unsupported_envs_are_refused_saying_why():
    with pytest.raises(ValueError, match="Unknown env name 'NoSuchEnv-v0'.*HalfCheetah"):
        make_env("NoSuchEnv-v0")
    with pytest.raises(TypeError, match="discrete|Discrete"):
        make_env("CartPole-v1")
    gym.register("OPCTestImage-v0", entry_point=_ImageEnv, max_episode_steps=10)
    with pytest.raises(ValueError, match="not images"):
        make_env("OPCTestImage-v0")
    gym.register("OPCTestUnbounded-v0", entry_point=_UnboundedEnv, max_episode_steps=10)
    with pytest.raises(ValueError, match="unbounded|finite"):
        make_env("OPCTestUnbounded-v0")
    with pytest.raises(ValueError, match="Unknown task 'fly'.*standard"):
        make_env("HalfCheetah-v5", "fly")
    with pytest.raises(ValueError, match="does not store"):
        register_task("HalfCheetah-v5", "height", lambda td: td["next", "z"], keys=["z"])
    with pytest.raises(ValueError, match="already has a task"):
        register_task("hopper", "forward", lambda td: td["next", "x_velocity"])
    with pytest.raises(ValueError, match="is taken"):
        register_env("Pendulum-v1", lambda: GymEnv("Pendulum-v1"), max_steps=10)


def test_gymnasium_assets_compile_without_mujoco_deprecation_lines():
    """HalfCheetah's XML (gymnasium's) uses settotalmass: its warning does not reach the user."""
    import subprocess
    import sys

    code = (
        "from torchrl_opc.envs import make_env\n"
        "make_env('HalfCheetah-v5', num_envs=2).rollout(2)\n"
        "import mujoco\n"  # a model of the user's own still gets MuJoCo's warning
        'mujoco.MjModel.from_xml_string(\'<mujoco><compiler settotalmass="3"/><worldbody>'
        '<body><geom size="1"/></body></worldbody></mujoco>\')\n'
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "ok"
    assert out.stderr.count("settotalmass") == 1  # the user's model's, not gymnasium's
