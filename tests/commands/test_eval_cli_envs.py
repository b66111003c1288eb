"""``sb3-worldvln eval --env ID``: the highway tasks and a user's registered env through the same CLI."""

import importlib.util
import json
import pathlib

import gymnasium as gym
import pytest

from sb3_worldvln.cli import main

EXAMPLE = pathlib.Path(__file__).resolve().parents[2] / "docs" / "examples" / "custom_env.py"
USER_ID = "tests/ColourGoal-v0"
# The tiny preset's smallest highway env: 32x32 frames, 1 + 4 context frames, K = 4.
HIGHWAY = dict(height=32, width=32, context_frames=4, segment_len=4, max_segments=2)

pytestmark = pytest.mark.usefixtures("one_thread")


def _eval(tmp_path, *argv: str) -> tuple[int, dict | None]:
    out = tmp_path / "out.json"
    rc = main(["eval", *argv, "--json", str(out), "--no-progress"])
    return rc, (json.loads(out.read_text()) if out.exists() else None)


def _tiny_model(venv, path) -> str:
    from stable_baselines3 import PPO

    from sb3_worldvln.policy import WorldVLNPolicy

    PPO(WorldVLNPolicy, venv, n_steps=2, batch_size=2, policy_kwargs={"preset": "tiny"}, seed=0).save(path)
    return str(path) + ".zip"


@pytest.fixture(scope="module")
def user_env():
    """docs/custom_env.md's example env, registered as a user would register theirs."""
    spec = importlib.util.spec_from_file_location("custom_env_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    gym.register(USER_ID, entry_point=module.ColourGoalEnv, kwargs={"max_segments": 4})
    yield module
    gym.registry.pop(USER_ID)


def test_a_tiny_policy_on_a_highway_env(tmp_path):
    from sb3_worldvln.env_util import make_vec_env

    venv = make_vec_env("worldvln/HighwayInstruct-v0", 1, vec_env_cls="dummy", env_kwargs=HIGHWAY)
    model = _tiny_model(venv, tmp_path / "highway")
    rc, report = _eval(tmp_path, "--model", model, "--env", "worldvln/HighwayInstruct-v0", "--episodes", "3",
                       "--n-envs", "2", "--instructions", "fixed,heldout", "--max-segments", "2")
    assert rc == 0 and list(report["rows"]) == ["fixed", "heldout"]
    assert (report["env"], report["split"], report["episodes"], report["policy"]) == (
        "worldvln/HighwayInstruct-v0", "test", 3, "highway")
    # The env is built from the model's spaces (K = 4, 32x32) plus the flags a model does not fix.
    assert report["env_config"] == {**HIGHWAY, "instruction_len": 48, "vocab_size": 4096, "tokenizer": "hashed-v1"}
    assert {"sr", "return", "length", "distance_to_goal", "classes", "std", "per_seed"} <= set(report)
    assert 1.0 <= report["length"] <= 2.0 and sum(c["n"] for c in report["classes"].values()) == 3
    # Exact episodes: the same ids are the same classes under every style.
    assert report["rows"]["fixed"]["classes"].keys() == report["rows"]["heldout"]["classes"].keys()


def test_a_users_registered_env(tmp_path, user_env):
    rc, oracle = _eval(tmp_path, "--model", "oracle", "--env", USER_ID, "--episodes", "4", "--n-envs", "3")
    assert rc == 0 and list(oracle["rows"]) == ["default"] and oracle["sr"] == 100.0
    assert set(oracle["classes"]) <= {"red", "blue"} and sum(c["n"] for c in oracle["classes"].values()) == 4
    rc, hover = _eval(tmp_path, "--model", "hover", "--env", USER_ID, "--episodes", "4", "--n-envs", "3")
    assert rc == 0 and hover["sr"] == 0.0 and hover["length"] == 4.0  # truncated at max_segments
    assert hover["distance_to_goal"] > oracle["distance_to_goal"]

    model = _tiny_model(gym.make(USER_ID), tmp_path / "mine")
    rc, report = _eval(tmp_path, "--model", model, "--env", USER_ID, "--episodes", "2", "--stochastic",
                       "--seeds", "0", "1")
    assert rc == 0 and [s["seed"] for s in report["per_seed"]] == [0, 1] and report["env_config"] == {}


def test_module_colon_id_imports_the_module_that_registers_the_id(tmp_path, monkeypatch, capsys):
    (tmp_path / "my_envs.py").write_text(
        "import gymnasium as gym, importlib.util\n"
        f"spec = importlib.util.spec_from_file_location('colour_goal', {str(EXAMPLE)!r})\n"
        "module = importlib.util.module_from_spec(spec)\nspec.loader.exec_module(module)\n"
        "gym.register('tests/FromModule-v0', entry_point=module.ColourGoalEnv, kwargs={'max_segments': 3})\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        rc, report = _eval(tmp_path, "--model", "hover", "--env", "my_envs:tests/FromModule-v0", "--episodes", "2")
    finally:
        gym.registry.pop("tests/FromModule-v0", None)
    assert rc == 0 and report["env"] == "tests/FromModule-v0" and report["length"] == 3.0
    capsys.readouterr()
    assert main(["eval", "--model", "hover", "--env", "no_such_module_here:x/Y-v0"]) == 2
    assert "cannot import 'no_such_module_here'" in capsys.readouterr().out


def test_env_errors_are_one_line_and_exit_2(tmp_path, capsys, user_env):
    assert main(["eval", "--model", "hover", "--env", "worldvln/Mars-v0"]) == 2
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "--env 'worldvln/Mars-v0' is not a registered env id" in out[0]
    assert "worldvln/UAVFlow-v0" in out[0] and "worldvln/HighwayInstruct-v0" in out[0]
    assert main(["eval", "--model", "hover", "--env", USER_ID]) == 2
    assert "pass --episodes N" in capsys.readouterr().out
    assert main(["eval", "--model", "hover", "--env", USER_ID, "--episodes", "1", "--height", "32"]) == 2
    assert "--height configure the package's envs" in capsys.readouterr().out
    assert main(["eval", "--model", "hover", "--env", USER_ID, "--suite", "indoor"]) == 2
    assert "give one" in capsys.readouterr().out
    # The env refuses a reset option it does not know: its message, on one line.
    assert main(["eval", "--model", "hover", "--env", USER_ID, "--episodes", "1", "--instructions", "open",
                 "--no-progress"]) == 2
    assert "unknown reset options ['instructions']" in capsys.readouterr().out


def test_a_suite_id_runs_the_drone_protocol(tmp_path):
    args = ("--model", "hover", "--split", "val", "--episodes", "2", "--height", "24", "--width", "24",
            "--instructions", "fixed")
    rc, by_id = _eval(tmp_path, *args, "--env", "worldvln/IndoorUAV-v0")
    rc2, by_suite = _eval(tmp_path, *args, "--suite", "indoor")
    assert rc == rc2 == 0 and by_id == by_suite and by_id["suite"] == "indoor" and "ndtw" in by_id
