"""WorldVLNPolicy's guards: an untrained head's deterministic stop is explained, normalised frames or
instruction ids are refused with the VecNormalize fix."""

import warnings

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecNormalize

from sb3_worldvln import make_vec_env
from sb3_worldvln.distributions import BinnedCategoricalDistribution
from sb3_worldvln.policy import STOP_ACTION, WorldVLNPolicy, warn_if_untrained_stop

SIM = dict(height=32, width=32, context_frames=4, segment_len=4, max_segments=3)


@pytest.fixture(scope="module")
def venv():
    return make_vec_env("worldvln/UAVFlow-v0", n_envs=2, seed=0, env_kwargs=SIM)


def _model(env):
    torch.manual_seed(0)
    return PPO(WorldVLNPolicy, env, n_steps=4, batch_size=4, policy_kwargs=dict(preset="tiny"), seed=0)


def test_stop_threshold_is_the_drone_envs_default_rule():
    assert pytest.approx(min(0.03 / 0.5, 1.0 / 15.0)) == STOP_ACTION


def test_untrained_deterministic_stop_warns_once_and_evaluation_shows_why(venv):
    model = _model(venv)
    with pytest.warns(UserWarning, match="untrained .* ends after one segment"):
        _, lengths = evaluate_policy(model, venv, n_eval_episodes=2, return_episode_rewards=True)
    assert lengths == [1, 1]  # what the warning explains: the fresh head's ~0 action is a stop
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.predict(venv.reset(), deterministic=True)  # once per policy
        _model(venv).predict(venv.reset(), deterministic=False)  # sampled actions are not checked


def test_a_confident_stop_or_a_real_move_does_not_warn():
    dist = BinnedCategoricalDistribution(action_dim=8, n_bins=21)
    peaked = torch.full((2, 8, 21), -20.0)
    peaked[..., 10] = 0.0  # the centre bin: a deliberate, learned stop
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_if_untrained_stop(dist.proba_distribution(peaked), dist.mode())
        dist.proba_distribution(torch.zeros(2, 8, 21))
        warn_if_untrained_stop(dist, torch.full((2, 8), 0.5))  # uniform but moving: no stop to explain
    with pytest.warns(UserWarning, match="untrained"):
        warn_if_untrained_stop(dist, dist.mode())


def test_normalised_frames_or_ids_are_refused_naming_the_fix(venv):
    model = _model(VecNormalize(venv))
    with pytest.raises(ValueError, match=r"VecNormalize.*norm_obs_keys=\['state'\]"):
        model.learn(8)
    keep_raw = VecNormalize(venv, norm_obs_keys=["state"])
    model = _model(keep_raw)
    actions, _ = model.predict(keep_raw.reset(), deterministic=False)
    assert actions.shape == (2, 4, 4) and np.isfinite(actions).all()


def test_driving_actions_have_no_stop_rule_to_warn_about():
    from gymnasium import spaces

    obs_space = spaces.Dict(frames=spaces.Box(0, 255, (5, 32, 32, 3), np.uint8),
                            instruction=spaces.Box(0, 4095, (48,), np.int64),
                            state=spaces.Box(-1e4, 1e4, (7,), np.float32))
    policy = WorldVLNPolicy(obs_space, spaces.Box(-1, 1, (4, 2), np.float32), lambda _: 1e-3, preset="tiny")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy.predict({k: v[None] for k, v in obs_space.sample().items()}, deterministic=True)
