"""rl_zoo3 -optimize with the WorldVLN PPO sampler: the config's preset is kept, a trial's rollout fits -n."""

import inspect
from pathlib import Path

import pytest

pytest.importorskip("rl_zoo3")
optuna = pytest.importorskip("optuna")

from rl_zoo3 import hyperparams_opt  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402

from sb3_worldvln.commands import zoo  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[2] / "zoo_configs"


def _trial(n_steps: int, batch_size_pow: int = 7) -> optuna.trial.FixedTrial:
    return optuna.trial.FixedTrial({"n_steps": n_steps, "batch_size_pow": batch_size_pow, "learning_rate": 1e-4,
                                    "n_epochs": 2, "gamma": 0.99, "gae_lambda": 0.95, "clip_range": 0.2,
                                    "ent_coef": 1e-4, "max_grad_norm": 0.5})


def test_register_replaces_rl_zoo3s_ppo_sampler():
    zoo.register()
    assert hyperparams_opt.HYPERPARAMS_SAMPLER["ppo"] is zoo.sample_ppo_params


def test_ppo_sampler_keeps_the_policy_and_bounds_the_rollout():
    config = {"policy": "sb3_worldvln.policy.WorldVLNPolicy", "policy_kwargs": "dict(preset='small')"}
    params = zoo.sample_ppo_params(_trial(8), n_actions=32, n_envs=16, additional_args={}, n_timesteps=128)
    assert "policy_kwargs" not in params and "policy" not in params  # rl_zoo3 merges these over the config
    assert {**config, **params}["policy_kwargs"] == "dict(preset='small')"
    assert params["n_steps"] * 16 <= 128 and params["batch_size"] == 128  # a minibatch is at most one rollout
    assert set(params) <= set(inspect.signature(PPO).parameters)
    with pytest.raises(ValueError):  # 16 segments x 16 envs would outrun a 128-step trial: not a choice
        zoo.sample_ppo_params(_trial(16), n_actions=32, n_envs=16, additional_args={}, n_timesteps=128)
    assert zoo.sample_ppo_params(_trial(64), 32, 16, {})["n_steps"] == 64  # unknown budget: the largest choice


@pytest.mark.parametrize("argv, expected", [
    (["--algo", "ppo", "-n", "16", "-optimize", "--n-trials", "2"], 16),
    (["--algo", "ppo", "--n-timesteps", "300", "--n-trials", "2"], 300),
    (["--algo", "ppo", "-optimize", "--n-trials", "2"], None),
])
def test_trial_timesteps_reads_rl_zoo3s_n(argv, expected):
    assert zoo.trial_timesteps(argv) == expected


def test_optimize_ppo_trial_keeps_the_tiny_preset_and_its_steps(tmp_path):
    logs = tmp_path / "logs"
    zoo.train(["--algo", "ppo", "-conf", str(CONFIGS / "ppo.yml"), "--env", "worldvln/UAVFlow-v0", "-n", "16",
               "--seed", "0", "--num-threads", "1", "--env-kwargs", "height:32", "width:32", "context_frames:4",
               "segment_len:4", "max_segments:2", "-f", str(logs), "--eval-episodes", "1",
               "--hyperparams", "n_envs:4", "policy_kwargs:dict(preset='tiny')", "n_epochs:1",
               "-optimize", "--n-trials", "1", "--n-startup-trials", "1", "--n-evaluations", "1",
               "--sampler", "random", "--pruner", "none", "--no-optim-plots",
               "--optimization-log-path", str(tmp_path / "trials")])
    report = next((logs / "ppo").glob("report_worldvln-UAVFlow-v0_1-trials-16*.csv")).read_text().splitlines()
    assert ",COMPLETE" in report[1] and "params_n_steps" in report[0]
    model = PPO.load(tmp_path / "trials" / "trial_0" / "best_model.zip")
    assert model.policy.preset == "tiny" and model.num_timesteps <= 16
