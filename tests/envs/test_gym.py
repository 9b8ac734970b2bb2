"""make_env("gym:<id>"): any continuous gymnasium env, restorable where a backend for its engine exists."""
from __future__ import annotations

import subprocess
import sys
from functools import partial

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from c2l_rl import is_restorable, make_env, restore_sim_state
from c2l_rl.envs.backends import BACKENDS, detect_engine
from c2l_rl.envs.gym import SimStateGymEnv, UnrestorableGymEnv, make_gym
from c2l_rl.envs.registry import env_info


def test_env_without_engine_is_marked_not_restorable_with_a_clear_error():
    env = make_env("gym:Pendulum-v1", seed=0)
    assert env.restorable is False and not is_restorable(env)
    assert isinstance(env.base_env, UnrestorableGymEnv)
    assert "Pendulum-v1 runs on no physics engine" in env.not_restorable_reason
    check_env_specs(env, seed=0)
    td = env.rollout(5)
    assert "sim_state" not in td.keys() and td["observation"].dtype == torch.float32
    with pytest.raises(ValueError, match="cannot be restored: Pendulum-v1 runs on no physics engine"):
        restore_sim_state(env, torch.zeros(3, dtype=torch.float64))
    with pytest.raises(NotImplementedError, match="set_state"):  # TorchRL's own refusal (_supports_set_state)
        env.reset(TensorDict(sim_state=torch.zeros(3)), set_state=True)
    assert env_info("gym:Pendulum-v1").max_steps == 200  # the gymnasium spec's TimeLimit
    assert env_info("gym:Pendulum-v1").engine is None


def test_unrestorable_env_is_seeded_like_the_others():
    def rollout(seed):
        torch.manual_seed(0)
        return make_env("gym:Pendulum-v1", seed=seed).rollout(30, break_when_any_done=False)

    a, b, c = rollout(3), rollout(3), rollout(4)
    assert torch.equal(a["observation"], b["observation"]) and torch.equal(a["next", "reward"], b["next", "reward"])
    assert not torch.equal(a["observation"][0], c["observation"][0])
    env = make_env("gym:Pendulum-v1", seed=0, max_steps=7)
    td = env.rollout(20, break_when_any_done=False)
    assert td["next", "truncated"].squeeze(-1).nonzero().flatten().tolist() == [6, 13]  # StepCounter truncates
    assert not torch.equal(td["observation"][0], td["observation"][7])  # a fresh episode seed after truncation


def test_box2d_lunar_lander_through_gym_prefix_is_restorable():
    env = make_env("gym:LunarLanderContinuous-v3", seed=1)
    assert env.restorable is True and is_restorable(env)
    assert isinstance(env.base_env, SimStateGymEnv) and env.base_env.backend.engine == "box2d"
    assert env_info("gym:LunarLanderContinuous-v3").engine == "box2d"
    torch.manual_seed(0)
    data = env.rollout(40)
    for t in (5, 20, 39):
        td = restore_sim_state(env, data["sim_state"][t])
        assert torch.equal(td["observation"], data["observation"][t])
        td["action"] = data["action"][t]
        nxt = env.step(td)["next", "observation"]
        assert (nxt - data["next", "observation"][t]).abs().max() <= 1e-5


def test_box2d_env_without_a_backend_says_why():
    env = make_env("gym:BipedalWalker-v3", seed=0)
    assert env.restorable is False
    assert "runs on box2d, but its backend cannot restore it" in env.not_restorable_reason
    assert "LunarLander only" in env.not_restorable_reason
    windy = make_env("gym:LunarLander-v3", continuous=True, enable_wind=True)
    assert windy.restorable is False and "enable_wind" in windy.not_restorable_reason
    # a named benchmark must be restorable: it refuses instead
    with pytest.raises(ValueError, match="enable_wind"):
        make_env("LunarLanderContinuous", enable_wind=True)


def test_bullet_and_mujoco_ids_get_their_backends():
    env = make_env("gym:HopperBulletEnv-v0", seed=0)
    assert env.restorable and env.base_env.backend.engine == "bullet"
    assert detect_engine(env.base_env._env) == "bullet"
    assert set(BACKENDS) >= {"box2d", "bullet"}
    if "mujoco" in BACKENDS:
        pytest.importorskip("mujoco")
        cheetah = make_env("gym:HalfCheetah-v5", seed=0)
        assert cheetah.restorable and cheetah.base_env.backend.engine == "mujoco"


def test_batched_unrestorable_env():
    env = SerialEnv(2, partial(make_env, "gym:MountainCarContinuous-v0", seed=0))
    try:
        check_env_specs(env, seed=1)
        td = env.rollout(3)
        assert td["observation"].shape == (2, 3, 2)
        with pytest.raises(ValueError, match="no 'sim_state'"):
            restore_sim_state(env, torch.zeros(2, 4, dtype=torch.float64))
    finally:
        env.close()


def test_invalid_ids_and_action_spaces():
    with pytest.raises(ValueError, match="Box"):
        make_env("gym:CartPole-v1")
    with pytest.raises(ValueError, match="Unknown gymnasium id 'NoSuchEnv-v0'"):
        make_env("gym:NoSuchEnv-v0")
    with pytest.raises(ValueError, match="require_restorable|not restored"):
        make_gym("Pendulum-v1", require_restorable=True)
    with pytest.raises(ValueError, match="gym:<id>"):
        make_env("Pendulum-v1")


def test_building_and_stepping_envs_prints_nothing():
    """pybullet's C-level "build time" / "argv[0]=" lines (and anything else) stay out of the user's output."""
    code = ("import c2l_rl\n"
            "for name in ('HalfCheetahBullet', 'AntBullet', 'LunarLanderContinuous', 'HalfCheetah-v5'):\n"
            "    c2l_rl.make_env(name, seed=0).rollout(3)\n"
            "print('done')\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout == "done\n" and proc.stderr == "", (proc.stdout[-1000:], proc.stderr[-1000:])
