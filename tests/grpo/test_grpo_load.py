"""GRPO from a stage-1 or PPO zip, the one-env error, and VecNormalize of integer observation keys."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from grpo_toy_env import GoalReachEnv, make_vec_env
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_worldvln.grpo import GRPO

SMALL = dict(n_steps=4, batch_size=32, n_epochs=1, policy_kwargs=dict(net_arch=[16]), seed=0)


@pytest.fixture(scope="module")
def ppo_zip(tmp_path_factory):
    path = tmp_path_factory.mktemp("ppo") / "ppo.zip"
    ppo = PPO("MultiInputPolicy", make_vec_env(4), n_steps=16, batch_size=16, policy_kwargs=dict(net_arch=[16]),
              seed=0)
    ppo.learn(32)
    ppo.save(path)
    return path, {k: v.clone() for k, v in ppo.policy.state_dict().items()}


def test_load_of_a_ppo_zip_starts_grpo_from_its_policy(ppo_zip):
    path, expected = ppo_zip
    model = GRPO.load(path, env=make_vec_env(4), n_steps=4, batch_size=8, seed=0)
    assert isinstance(model, GRPO)
    assert (model.n_steps, model.batch_size, model.group_size, model.num_timesteps) == (4, 8, 4, 0)  # not PPO's 16
    for module in (model.policy, model.ref_policy):  # the loaded policy is also the reference
        assert all(th.equal(v, expected[k]) for k, v in module.state_dict().items())
    model.learn(16)
    assert not all(th.equal(v, expected[k]) for k, v in model.policy.state_dict().items())
    assert all(th.equal(v, expected[k]) for k, v in model.ref_policy.state_dict().items())


def test_load_of_a_ppo_zip_without_env_names_what_to_pass(ppo_zip):
    with pytest.raises(ValueError, match=r"no GRPO reference policy .* needs env=.*make_vec_env"):
        GRPO.load(ppo_zip[0])


def test_load_of_a_grpo_zip_is_unchanged(tmp_path):
    model = GRPO("MultiInputPolicy", make_vec_env(4), **SMALL)
    model.save(tmp_path / "grpo")  # no suffix given: SB3 adds .zip on save and load alike
    loaded = GRPO.load(tmp_path / "grpo", env=make_vec_env(4))
    assert loaded.n_steps == 4
    for a, b in ((model.policy, loaded.policy), (model.ref_policy, loaded.ref_policy)):
        assert all(th.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())


@pytest.mark.parametrize("env", [GoalReachEnv(), DummyVecEnv([GoalReachEnv])], ids=["gym.Env", "one-env VecEnv"])
def test_one_env_error_says_how_to_build_the_vec_env(env):
    with pytest.raises(ValueError, match=r"n_envs=1 is not a multiple of group_size=4.*"
                                         r"sb3_worldvln\.make_vec_env\(env_id, n_envs=4\)"):
        GRPO("MultiInputPolicy", env, **SMALL)


class TokenEnv(gym.Env):
    """Dict observations with integer token ids beside a float vector (the simulator's layout in small)."""

    observation_space = spaces.Dict(ids=spaces.Box(0, 63, (4,), np.int64),
                                    pos=spaces.Box(-10, 10, (2,), np.float32))
    action_space = spaces.Box(-1, 1, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, True, False, {}


def test_vec_normalize_of_integer_keys_is_refused_at_construction():
    venv = DummyVecEnv([TokenEnv] * 4)
    with pytest.raises(ValueError, match=r"VecNormalize normalises the observation keys \['ids'\].*"
                                         r"VecNormalize\(venv, norm_obs_keys=\['pos'\]\)"):
        GRPO("MultiInputPolicy", VecNormalize(venv), exact_reset=True, **SMALL)
    GRPO("MultiInputPolicy", VecNormalize(venv, norm_obs_keys=["pos"]), exact_reset=True, **SMALL)
    model = GRPO("MultiInputPolicy", venv, exact_reset=True, **SMALL)
    with pytest.raises(ValueError, match="norm_obs_keys"):
        model.set_env(VecNormalize(DummyVecEnv([TokenEnv] * 4)))


def test_vec_normalize_of_the_simulator_names_state():
    from sb3_worldvln import make_vec_env as make_sim

    venv = make_sim("worldvln/UAVFlow-v0", n_envs=4, env_kwargs=dict(height=16, width=16))
    with pytest.raises(ValueError, match=r"\['frames', 'instruction'\].*norm_obs_keys=\['state'\]"):
        GRPO("WorldVLNPolicy", VecNormalize(venv), policy_kwargs=dict(preset="tiny"))
