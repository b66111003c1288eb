"""rl_zoo3 integration: GRPO registered, the shipped configs, tiny train / enjoy / -optimize runs."""

import inspect
from pathlib import Path

import gymnasium as gym
import pytest
import torch
import yaml

pytest.importorskip("rl_zoo3")

from rl_zoo3 import hyperparams_opt  # noqa: E402
from rl_zoo3.utils import ALGOS, get_class_by_name  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402

from sb3_worldvln.cli import main  # noqa: E402
from sb3_worldvln.commands import zoo  # noqa: E402
from sb3_worldvln.grpo import GRPO  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[2] / "zoo_configs"
ENV_IDS = ("worldvln/UAVFlow-v0", "worldvln/IndoorUAV-v0", "worldvln/HighwayInstruct-v0", "worldvln/ParkingInstruct-v0")
# The tiny preset's smallest env and a run of a few segments.
ENV_ARGS = ["-n", "16", "--seed", "0", "--num-threads", "1",
            "--env-kwargs", "height:32", "width:32", "context_frames:4", "segment_len:4", "max_segments:2"]
TINY = ["--env", "worldvln/UAVFlow-v0", *ENV_ARGS]
TINY_PARAMS = ["n_envs:4", "policy_kwargs:dict(preset='tiny')", "n_steps:2", "batch_size:8", "n_epochs:1"]
RUN_KEYS = {"n_envs", "n_timesteps"}  # consumed by rl_zoo3, not passed to the algorithm


@pytest.fixture(autouse=True)
def _restore_threads():
    # rl_zoo3's --num-threads sets torch's thread count for the whole process.
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def test_register_adds_grpo_to_rl_zoo3():
    zoo.register()
    assert ALGOS["grpo"] is GRPO
    assert hyperparams_opt.HYPERPARAMS_SAMPLER["grpo"] is zoo.sample_grpo_params
    assert zoo.convert_grpo_params({"batch_size_pow": 5, "kl_coef": 0.1}) == {"batch_size": 32, "kl_coef": 0.1}
    optuna = pytest.importorskip("optuna")
    trial = optuna.trial.FixedTrial({"learning_rate": 1e-4, "batch_size_pow": 4, "n_epochs": 2, "clip_range": 0.1,
                                     "kl_coef": 0.0, "advantage_mode": "loo", "gamma": 0.9, "max_grad_norm": 0.5})
    params = zoo.sample_grpo_params(trial, n_actions=8, n_envs=4, additional_args={})
    assert params["batch_size"] == 16 and "batch_size_pow" not in params
    assert set(params) <= set(inspect.signature(GRPO).parameters)


@pytest.mark.parametrize("net_arch", ["tiny", "medium"])
def test_rl_zoo3_ppo_sampler_params_build_the_worldvln_policy(net_arch):
    # Under -optimize rl_zoo3 replaces the config's policy_kwargs with the sampler's (net_arch and
    # activation_fn), so the trial's policy is built from exactly these.
    optuna = pytest.importorskip("optuna")
    trial = optuna.trial.FixedTrial({"batch_size_pow": 3, "n_steps_pow": 5, "one_minus_gamma": 0.01,
                                     "one_minus_gae_lambda": 0.05, "learning_rate": 1e-4, "ent_coef": 1e-3,
                                     "clip_range": 0.2, "n_epochs": 1, "max_grad_norm": 0.5,
                                     "net_arch": net_arch, "activation_fn": "relu"})
    params = hyperparams_opt.sample_ppo_params(trial, n_actions=32, n_envs=1, additional_args={})
    zoo.register()
    env = gym.make("worldvln/UAVFlow-v0", height=32, width=32, context_frames=4, segment_len=4)
    model = PPO(get_class_by_name("sb3_worldvln.policy.WorldVLNPolicy"), env, seed=0, **params)
    vf = params["policy_kwargs"]["net_arch"]["vf"]
    head = model.policy.value_net
    assert [m.out_features for m in head if isinstance(m, torch.nn.Linear)] == [*vf, 1]
    assert sum(isinstance(m, torch.nn.ReLU) for m in head) == len(vf)


@pytest.mark.parametrize("name,algo", [("grpo.yml", GRPO), ("ppo.yml", PPO), ("ppo_mlp.yml", PPO)])
def test_configs_name_every_env_and_only_valid_arguments(name, algo):
    config = yaml.safe_load((CONFIGS / name).read_text())
    assert set(ENV_IDS) <= set(config)
    valid = set(inspect.signature(algo).parameters) | RUN_KEYS
    for env_id in ENV_IDS:
        entry = config[env_id]
        assert set(entry) <= valid, set(entry) - valid
        if name == "ppo_mlp.yml":
            # The baseline is ppo.yml with the policy swapped: the same settings otherwise.
            ppo = yaml.safe_load((CONFIGS / "ppo.yml").read_text())[env_id]
            assert {k: v for k, v in ppo.items() if k not in ("policy", "policy_kwargs")} == {
                k: v for k, v in entry.items() if k != "policy"}
            assert get_class_by_name(entry["policy"]).__name__ == "ScaledMultiInputPolicy"
            continue
        assert eval(entry["policy_kwargs"])["preset"] in ("tiny", "small", "base")
        if algo is GRPO:
            assert entry["n_envs"] % entry["group_size"] == 0
        else:
            # PPO names the policy by its dotted path, which rl_zoo3 imports.
            assert get_class_by_name(entry["policy"]).__name__ == "WorldVLNPolicy"


def test_mlp_baseline_config_trains_on_scaled_inputs(tmp_path):
    from sb3_worldvln.mlp_baseline import ScaledIntegerExtractor

    logs = str(tmp_path / "logs")
    zoo.train(["--algo", "ppo", "-conf", str(CONFIGS / "ppo_mlp.yml"), *TINY, "-f", logs, "--eval-freq", "-1",
               "--hyperparams", "n_envs:4", "n_steps:2", "batch_size:8", "n_epochs:1"])
    model = PPO.load(tmp_path / "logs" / "ppo" / "worldvln-UAVFlow-v0_1" / "worldvln-UAVFlow-v0.zip")
    extractor = model.policy.features_extractor
    assert isinstance(extractor, ScaledIntegerExtractor)
    assert extractor.scales == {"frames": 255.0, "instruction": 4095.0}


@pytest.mark.parametrize("env_id", ["worldvln/UAVFlow-v0", "worldvln/HighwayInstruct-v0"])
def test_grpo_train_then_enjoy_through_the_cli(tmp_path, env_id):
    logs = str(tmp_path / "logs")
    assert main(["zoo", "train", "--algo", "grpo", "-conf", str(CONFIGS / "grpo.yml"), "--env", env_id, *ENV_ARGS,
                 "-f", logs, "--eval-freq", "-1", "--hyperparams", *TINY_PARAMS]) == 0
    # rl_zoo3's layout, the env id's "/" written as "-".
    name = env_id.replace("/", "-")
    run = tmp_path / "logs" / "grpo" / f"{name}_1"
    saved = run / f"{name}.zip"
    assert saved.is_file() and (run / name / "config.yml").is_file()
    model = GRPO.load(saved)
    assert type(model.policy).__name__ == "WorldVLNPolicy" and model.num_timesteps >= 16
    assert main(["zoo", "enjoy", "--algo", "grpo", "--env", env_id, "-f", logs, "--exp-id", "1",
                 "--no-render", "-n", "3", "--num-threads", "1"]) == 0


def test_ppo_checkpoint_initialises_grpo_and_its_reference(tmp_path):
    logs = str(tmp_path / "logs")
    zoo.train(["--algo", "ppo", "-conf", str(CONFIGS / "ppo.yml"), *TINY, "-f", logs, "--eval-freq", "-1",
               "--hyperparams", *TINY_PARAMS])
    ppo_zip = tmp_path / "logs" / "ppo" / "worldvln-UAVFlow-v0_1" / "worldvln-UAVFlow-v0.zip"
    ppo_params = PPO.load(ppo_zip).policy.state_dict()
    callback = f"callback:[{{'sb3_worldvln.grpo.InitFromCheckpoint': {{'path': {str(ppo_zip)!r}}}}}]"
    # Another seed than PPO's, so that an uninitialised GRPO policy could not equal PPO's.
    zoo.train(["--algo", "grpo", "-conf", str(CONFIGS / "grpo.yml"), *TINY, "--seed", "1", "-f", logs,
               "--eval-freq", "-1", "--hyperparams", *TINY_PARAMS, callback])
    grpo = GRPO.load(tmp_path / "logs" / "grpo" / "worldvln-UAVFlow-v0_1" / "worldvln-UAVFlow-v0.zip")
    assert all(torch.equal(v, ppo_params[k]) for k, v in grpo.ref_policy.state_dict().items())


def test_optimize_runs_trials_with_grpo(tmp_path):
    logs = tmp_path / "logs"
    zoo.train(["--algo", "grpo", "-conf", str(CONFIGS / "grpo.yml"), *TINY, "-f", str(logs), "--eval-episodes", "1",
               "--hyperparams", "n_envs:4", "policy_kwargs:dict(preset='tiny')", "n_steps:2",
               "-optimize", "--n-trials", "2", "--n-startup-trials", "1", "--n-evaluations", "1",
               "--sampler", "random", "--pruner", "none", "--no-optim-plots"])
    reports = list((logs / "grpo").glob("report_worldvln-UAVFlow-v0_2-trials-*.csv"))
    assert len(reports) == 1
    rows = reports[0].read_text().splitlines()
    assert len(rows) == 3 and "params_kl_coef" in rows[0] and ",COMPLETE" in rows[1] + rows[2]
