"""A pretrained-vector policy through the commands: eval rebuilds the model's tokenizer, names the words of
a user's file it does not know, and compare passes the tokenizer to every env."""

import json

import pytest
from stable_baselines3 import PPO

from sb3_worldvln.checkpoints import model_env_config
from sb3_worldvln.cli import main
from sb3_worldvln.env_util import make_vec_env
from sb3_worldvln.experiments.compare import CompareConfig
from sb3_worldvln.policy import WorldVLNPolicy

ENV = dict(height=32, width=32, context_frames=4, segment_len=4, max_segments=2)


pytestmark = pytest.mark.usefixtures("one_thread")


def test_eval_rebuilds_the_glove_env_and_names_unknown_words(tmp_path, capsys):
    env = make_vec_env("worldvln/UAVFlow-v0", n_envs=2, seed=0, env_kwargs={**ENV, "tokenizer": "glove"})
    model = PPO(WorldVLNPolicy, env, n_steps=2, batch_size=4, n_epochs=1, policy_kwargs=dict(preset="tiny"))
    model.save(tmp_path / "glove.zip")
    assert model_env_config(model)["tokenizer"] == "glove-v1"
    phrasings = tmp_path / "mine.yaml"
    phrasings.write_text("retreat:\n  - 'Skedaddle away from {object}, zorblax.'\n")
    out = tmp_path / "out.json"
    rc = main(["eval", "--model", str(tmp_path / "glove.zip"), "--split", "val", "--episodes", "2", "--n-envs", "2",
               "--instructions", f"fixed,{phrasings}", "--json", str(out), "--no-progress"])
    assert rc == 0
    err = capsys.readouterr().err
    assert f"does not know these words of {phrasings}: skedaddle, zorblax (tokenizer glove-v1)" in err
    report = json.loads(out.read_text())
    assert set(report["rows"]) == {"fixed", str(phrasings)} and report["env_config"]["tokenizer"] == "glove-v1"
    rc = main(["imagine", "--model", str(tmp_path / "glove.zip"), "--episode-id", "3", "--instructions",
               str(phrasings), "--out", str(tmp_path / "imagine")])
    assert rc == 0 and "skedaddle, zorblax" in capsys.readouterr().err


def test_compare_config_carries_the_tokenizer_to_every_env():
    assert CompareConfig(tokenizer="glove").env_config["tokenizer"] == "glove"
    with pytest.raises(ValueError, match="tokenizer='bert' is not one of"):
        CompareConfig(tokenizer="bert")


def test_evaluate_refuses_a_model_whose_tokenizer_is_not_the_envs():
    from sb3_worldvln.evaluation import SB3Policy, evaluate

    env = make_vec_env("worldvln/UAVFlow-v0", n_envs=2, seed=0, env_kwargs={**ENV, "tokenizer": "glove"})
    model = PPO(WorldVLNPolicy, env, n_steps=2, batch_size=4, n_epochs=1, policy_kwargs=dict(preset="tiny"))
    with pytest.raises(ValueError, match="tokenizer='glove-v1'.*tokenizer='hashed-v1'.*model_env_config"):
        evaluate(SB3Policy(model), "uavflow", "val", episodes=2, progress=False, **ENV)
    assert evaluate(SB3Policy(model), "uavflow", "val", episodes=2, progress=False, **ENV, tokenizer="glove").episodes
