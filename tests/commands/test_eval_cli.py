"""``sb3-worldvln eval``: baselines and saved GRPO / PPO models through the CLI, JSON contents, errors."""

import json

import numpy as np
import pytest

from sb3_worldvln.checkpoints import load_model
from sb3_worldvln.cli import main

# The tiny preset's smallest env: 32x32 frames, 1 + 4 context frames, K = 4.
ENV = dict(height=32, width=32, context_frames=4, segment_len=4, max_segments=2)
KEYS = {"suite", "split", "instructions", "episodes", "sr", "sr_1m", "ne", "ndtw", "classes", "per_seed"}


pytestmark = pytest.mark.usefixtures("one_thread")


def _eval(tmp_path, *argv: str) -> tuple[int, dict | None]:
    out = tmp_path / "out.json"
    rc = main(["eval", *argv, "--json", str(out), "--no-progress"])
    return rc, (json.loads(out.read_text()) if out.exists() else None)


def test_baselines_write_the_json_keys(tmp_path):
    rc, hover = _eval(tmp_path, "--model", "hover", "--suite", "uavflow", "--split", "val", "--episodes", "10",
                      "--height", "24", "--width", "24")
    assert rc == 0 and set(hover) >= KEYS
    assert (hover["suite"], hover["split"], hover["instructions"], hover["episodes"]) == ("uavflow", "val", "fixed", 10)
    assert hover["sr"] == 0.0 and hover["seeds"] == [0]
    assert sum(c["n"] for c in hover["classes"].values()) == 10
    for stats in hover["classes"].values():
        assert set(stats) >= {"n", "sr", "ne", "ndtw", "position_ok", "yaw_ok"}
    # Hovering keeps a Turn episode's position but not its heading (30-75 degrees off the goal's).
    assert (hover["classes"]["turn"]["position_ok"], hover["classes"]["turn"]["yaw_ok"]) == (100.0, 0.0)

    md = tmp_path / "oracle.md"
    rc, oracle = _eval(tmp_path, "--model", "oracle", "--suite", "indoor", "--split", "test", "--episodes", "3",
                       "--height", "24", "--width", "24", "--markdown", str(md))
    assert rc == 0 and oracle["sr"] == 100.0 and set(oracle["classes"]) == {"easy", "medium", "hard"}
    text = md.read_text()
    assert "NDTW per difficulty" in text and "| oracle | fixed | 100.0 | 100.0 | 100.0 | 100.0 |" in text
    assert "Within the position rule" in text and "Within the yaw rule" in text


def test_random_seeds_report_mean_and_spread(tmp_path):
    rc, report = _eval(tmp_path, "--model", "random", "--split", "val", "--episodes", "4", "--seeds", "0", "1", "2",
                       "--height", "24", "--width", "24", "--n-envs", "4")
    assert rc == 0 and [s["seed"] for s in report["per_seed"]] == [0, 1, 2]
    ne = [s["ne"] for s in report["per_seed"]]
    assert len(set(ne)) == 3, "different seeds must drive the random baseline differently"
    assert report["ne"] == pytest.approx(np.mean(ne)) and report["std"]["ne"] == pytest.approx(np.std(ne))
    group = next(iter(report["classes"]))
    per_seed = [s["classes"][group]["ne"] for s in report["per_seed"]]
    assert report["classes"][group]["ne"] == pytest.approx(np.mean(per_seed))
    rc, again = _eval(tmp_path, "--model", "random", "--split", "val", "--episodes", "4", "--seeds", "1",
                      "--height", "24", "--width", "24", "--n-envs", "4")
    assert again["ne"] == pytest.approx(ne[1]), "a seed must reproduce its result"


@pytest.fixture(scope="module")
def saved_models(tmp_path_factory):
    from stable_baselines3 import PPO

    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.grpo import GRPO
    from sb3_worldvln.policy import WorldVLNPolicy

    folder = tmp_path_factory.mktemp("models")
    env = AerialVLNVecEnv(4, **ENV)
    ppo = PPO(WorldVLNPolicy, env, n_steps=2, batch_size=8, n_epochs=1, policy_kwargs={"preset": "tiny"}, seed=0)
    ppo.learn(8)
    ppo.save(folder / "ppo")
    grpo = GRPO("WorldVLNPolicy", env, n_steps=2, batch_size=8, n_epochs=1, policy_kwargs={"preset": "tiny"}, seed=0)
    grpo.learn(8)
    grpo.save(folder / "grpo")
    return {"ppo": str(folder / "ppo.zip"), "grpo": str(folder / "grpo.zip")}


@pytest.mark.parametrize("algo", ["ppo", "grpo"])
def test_saved_model_is_evaluated_in_its_own_env_config(tmp_path, saved_models, algo):
    assert type(load_model(saved_models[algo])).__name__ == algo.upper()
    rc, report = _eval(tmp_path, "--model", saved_models[algo], "--split", "val", "--episodes", "3",
                       "--seeds", "0", "1", "--n-envs", "3")
    assert rc == 0 and set(report) >= KEYS and report["episodes"] == 3
    expected = dict(height=32, width=32, context_frames=4, segment_len=4, instruction_len=48, vocab_size=4096,
                    tokenizer="hashed-v1")
    assert report["env_config"] == expected
    assert report["policy"] == algo and not report["stochastic"]
    # Deterministic actions on exact episodes: every seed scores the same.
    assert report["per_seed"][0]["ne"] == pytest.approx(report["per_seed"][1]["ne"]) and report["std"]["ne"] == 0


def test_deterministic_mode_reaches_the_policy(tmp_path, saved_models, capsys):
    rc, report = _eval(tmp_path, "--model", saved_models["ppo"], "--split", "val", "--episodes", "2",
                       "--n-envs", "2", "--deterministic-mode", "argmax")
    assert rc == 0 and report["deterministic_mode"] == "argmax"
    rc, report = _eval(tmp_path, "--model", saved_models["ppo"], "--split", "val", "--episodes", "2", "--n-envs", "2")
    assert rc == 0 and report["deterministic_mode"] == "expected"
    assert main(["eval", "--model", "hover", "--deterministic-mode", "argmax"]) == 2
    assert "needs a WorldVLN model; --model is a baseline" in capsys.readouterr().out


def test_errors_name_the_bad_argument(tmp_path, saved_models, capsys):
    assert main(["eval", "--model", "hover", "--suite", "mars"]) == 2
    assert "--suite 'mars'" in capsys.readouterr().out
    assert main(["eval", "--model", str(tmp_path / "missing.zip")]) == 2
    assert "no such file" in capsys.readouterr().out
    junk = tmp_path / "junk.zip"
    junk.write_text("not a zip")
    assert main(["eval", "--model", str(junk)]) == 2
    assert "not an SB3 zip" in capsys.readouterr().out
    assert main(["eval", "--model", saved_models["ppo"], "--height", "64"]) == 2
    assert "contradicts the model" in capsys.readouterr().out
    assert main(["eval", "--model", "hover", "--split", "train"]) == 2
    with pytest.raises(ValueError, match="could not be loaded as GRPO or PPO"):
        import zipfile

        with zipfile.ZipFile(tmp_path / "empty.zip", "w") as archive:
            archive.writestr("data", "{}")
        load_model(str(tmp_path / "empty.zip"))


def test_one_run_reports_fixed_open_heldout_and_a_user_file(tmp_path):
    mine = tmp_path / "mine.yaml"
    mine.write_text("forward:\n  - 'Scoot ahead {distance}'\n")
    md = tmp_path / "rows.md"
    rc, report = _eval(tmp_path, "--model", "oracle", "--suite", "indoor", "--split", "val", "--episodes", "3",
                       "--height", "24", "--width", "24", "--instructions", f"fixed,open,heldout,{mine}",
                       "--markdown", str(md))
    assert rc == 0 and list(report["rows"]) == ["fixed", "open", "heldout", str(mine)]
    for style, row in report["rows"].items():
        assert set(row) >= KEYS and row["instructions"] == style and row["episodes"] == 3 and row["sr"] == 100.0
    # The top level is the first style's row, as the one-style reports were.
    assert report["instructions"] == "fixed" and report["sr"] == report["rows"]["fixed"]["sr"]
    text = md.read_text()
    for cell in ("| oracle | fixed |", "| oracle | open |", "| oracle | heldout |", "| oracle | file |"):
        assert cell in text
    assert "heldout: phrasings no training run sees" in text
    rc, default = _eval(tmp_path, "--model", "hover", "--split", "val", "--episodes", "2", "--height", "24",
                        "--width", "24")
    assert rc == 0 and list(default["rows"]) == ["fixed", "open", "heldout"]


@pytest.mark.parametrize(
    ("content", "match"),
    [(b"turn: [Face {object}\nmove: {{{\n", r"garbage\.yaml: not valid YAML: line \d+, column \d+: "),
     (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", r"garbage\.yaml: not UTF-8 text"),
     (b"- just\n- a list\n", r"garbage\.yaml: expected a mapping of class id -> list of templates, got list"),
     (b"move:\n  - 'Fly to {object}'\n", r"garbage\.yaml: class 'move', template 'Fly to \{object\}': missing slot")],
)
def test_a_malformed_instruction_file_is_one_line_and_exit_2(tmp_path, capsys, content, match):
    import re

    path = tmp_path / "garbage.yaml"
    path.write_bytes(content)
    assert main(["eval", "--model", "hover", "--instructions", str(path), "--episodes", "1", "--no-progress"]) == 2
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sb3-worldvln eval: error: "), captured.out
    assert re.search(match, lines[0]) and "Traceback" not in captured.err


def test_instruction_style_errors(capsys):
    assert main(["eval", "--model", "hover", "--instructions", "fixed,poetry"]) == 2
    assert "instruction source 'poetry' is neither a built-in style" in capsys.readouterr().out
    assert main(["eval", "--model", "hover", "--instructions", "fixed,fixed"]) == 2
    assert "repeats a style" in capsys.readouterr().out
    assert main(["eval", "--model", "hover", "--instructions", "fixed,"]) == 2
    assert "has an empty entry" in capsys.readouterr().out
