"""Behaviour cloning fits an SB3 policy to the demonstrations' expert segments."""

import numpy as np
import torch
from stable_baselines3 import PPO

from sb3_worldvln.bc import behaviour_clone, demo_observations
from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
from sb3_worldvln.mlp_baseline import MLP_POLICY_KWARGS, ScaledIntegerExtractor
from sb3_worldvln.sft import DemoData, collect_demonstrations


def test_behaviour_cloning_raises_the_expert_likelihood(tmp_path):
    collect_demonstrations("uavflow", tmp_path, 6, n_envs=3, progress=False, height=32, width=32)
    data = DemoData(tmp_path)
    env = AerialVLNVecEnv(2, suite="uavflow", height=32, width=32)
    model = PPO("MultiInputPolicy", env, n_steps=8, batch_size=8, seed=0, learning_rate=1e-3, device="cpu",
                policy_kwargs=MLP_POLICY_KWARGS)
    extractor = model.policy.features_extractor
    assert isinstance(extractor, ScaledIntegerExtractor)
    assert extractor.scales == {"frames": 255.0, "instruction": 4095.0}  # the state is float: unscaled
    index = np.arange(len(data))
    obs = demo_observations(data, index)
    # The observations are what the env showed before each segment (the first sample: the first frame).
    assert obs["frames"].shape == (len(data), 9, 32, 32, 3)
    np.testing.assert_array_equal(obs["frames"][0, 1], data.frames[0])

    def fit() -> tuple[float, float]:
        """Negative log-likelihood (nats per segment) and mean squared error of the mean action."""
        with torch.no_grad():
            tensors, _ = model.policy.obs_to_tensor(obs)
            actions = torch.as_tensor(data.expert_action[index]).flatten(1)
            nll = -float(model.policy.evaluate_actions(tensors, actions)[1].mean())
            mean = model.policy.get_distribution(tensors).distribution.mean
            return nll, float(((mean - actions) ** 2).mean())

    nll_before, error_before = fit()
    stats = behaviour_clone(model, data, seconds=60, batch_size=16, max_steps=60, progress=False)
    nll_after, error_after = fit()
    assert stats["steps"] == 60
    assert nll_after < nll_before - 2 and error_after < error_before
