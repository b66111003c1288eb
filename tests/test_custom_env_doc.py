"""docs/custom_env.md's example env runs as the doc says: it passes SB3's checker, its exact resets give
GRPO exact groups, and GRPO and PPO train WorldVLNPolicy on it; the doc shows the file's code verbatim."""

from __future__ import annotations

import importlib.util
import pathlib
import re
import runpy
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env

import sb3_worldvln
from sb3_worldvln import GRPO
from sb3_worldvln.policy import WorldVLNPolicy

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "docs" / "examples" / "custom_env.py"
DOC = ROOT / "docs" / "custom_env.md"
TINY = {"preset": "tiny"}


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("custom_env_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


pytestmark = pytest.mark.usefixtures("one_thread")


def _policy_parameters(model) -> torch.Tensor:
    return torch.cat([p.detach().flatten().clone() for p in model.policy.parameters() if p.requires_grad])


def test_the_doc_shows_the_example_file_verbatim():
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.DOTALL)
    assert EXAMPLE.read_text() in blocks, "docs/custom_env.md must show docs/examples/custom_env.py as one block"


def test_example_env_keeps_the_contract(example):
    env = example.ColourGoalEnv()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SB3's checker recommends flat vectors over (T, H, W, 3) frames
        check_env(env)
    first, info = env.reset(options={"episode_id": 5, "split": "test"})
    again, _ = env.reset(options={"episode_id": 5, "split": "test"})
    other, _ = env.reset(options={"episode_id": 6, "split": "test"})
    assert all(np.array_equal(first[key], again[key]) for key in first)
    assert not np.array_equal(first["frames"], other["frames"])
    env.reset(options={"episode_id": 5, "split": "test"})
    for _ in range(env.max_segments):  # the expert reaches the goal
        _, _, terminated, truncated, info = env.step(info["expert_action"])
        if terminated or truncated:
            break
    assert info["success"] and info["metrics"]["position_error"] < example.SUCCESS_M
    for bad in ({"episode_id": 3.7}, {"episode": 3}, {"split": "dev"}):
        with pytest.raises(ValueError, match="not valid|unknown"):
            env.reset(options=bad)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.full(env.action_space.shape, np.nan, np.float32))


def test_grpo_forms_exact_groups_and_learns(example):
    venv = example.make_vec_env(n_groups=2, group_size=4)
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*supports_exact_reset.*")  # no fallback to shared seeds
        model = GRPO("WorldVLNPolicy", venv, group_size=4, n_steps=6, batch_size=16, n_epochs=1,
                     learning_rate=1e-3, policy_kwargs=TINY, seed=0)
    assert model._exact
    obs, _ = model._reset_groups(venv)  # the members of each group start the same episode
    for group in obs["frames"].reshape(2, 4, *obs["frames"].shape[1:]):
        assert all(np.array_equal(group[0], member) for member in group[1:])
    assert not np.array_equal(obs["frames"][0], obs["frames"][4])
    before = _policy_parameters(model)
    model.learn(8 * 6)
    assert model.num_timesteps >= 8 * 6
    assert not torch.equal(before, _policy_parameters(model))


def test_ppo_trains_worldvln_policy_on_it(example):
    venv = example.make_vec_env(n_groups=1, group_size=4)
    model = PPO(WorldVLNPolicy, venv, n_steps=4, batch_size=16, n_epochs=1, policy_kwargs=TINY, seed=0)
    before = _policy_parameters(model)
    model.learn(16)
    assert not torch.equal(before, _policy_parameters(model))
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (4, 4, 2)


def test_a_registered_id_goes_through_make_vec_env(example):
    env_id = "custom-env-doc/ColourGoal-v0"
    gym.register(env_id, entry_point=example.ColourGoalEnv)
    try:
        venv = sb3_worldvln.make_vec_env(env_id, n_envs=4, vec_env_cls="dummy")
        assert venv.get_attr("supports_exact_reset") == [True] * 4
        model = GRPO("WorldVLNPolicy", venv, group_size=4, n_steps=2, policy_kwargs=TINY)
        assert model._exact
    finally:
        del gym.registry[env_id]


def test_the_example_runs_as_a_script(capsys):
    runpy.run_path(str(EXAMPLE), run_name="__main__")
    assert "GRPO and PPO trained WorldVLNPolicy" in capsys.readouterr().out
