"""The comparison's method table and config."""

import dataclasses

import pytest

from sb3_worldvln.experiments.compare import LABELS, METHOD_TABLE, METHODS, CompareConfig, Method
from sb3_worldvln.experiments.compare_report import format_report, summarise


def test_the_table_holds_todays_methods_in_the_reports_order():
    assert METHODS == ("sft", "sft_grpo", "fullseq_sft", "fullseq_grpo", "direct_sft", "direct_grpo", "ppo_mlp",
                       "ppo_mlp_bc", "ppo_worldvln")
    assert list(LABELS.values()) == [
        "WorldVLN SFT", "WorldVLN SFT + GRPO", "Full-sequence SFT", "Full-sequence SFT + GRPO", "Direct mapping SFT",
        "Direct mapping SFT + GRPO", "PPO MultiInputPolicy", "PPO MultiInputPolicy (BC init)",
        "PPO WorldVLNPolicy (SFT init)"]
    rows = {m.name: (m.stage1, m.learner, m.budget) for m in METHOD_TABLE}
    assert rows["fullseq_sft"] == ("fullseq", None, "demos")
    assert rows["direct_grpo"] == ("direct", "grpo", "demos_then_rl")
    assert rows["ppo_mlp"] == (None, "ppo", "all_rl") and rows["ppo_mlp_bc"] == ("bc", "ppo", "demos_then_rl")
    assert rows["ppo_worldvln"] == ("wam", "ppo", "demos_then_rl")
    with pytest.raises(dataclasses.FrozenInstanceError):
        METHOD_TABLE[0].label = "renamed"


def test_every_budget_rule_spends_demo_segments_plus_rl_timesteps():
    by_name = {m.name: m for m in METHOD_TABLE}
    assert by_name["sft"].segments(400, 64) == (400, 0)  # the demonstrations only: left of the others
    assert by_name["sft_grpo"].segments(400, 64) == (400, 64)
    assert by_name["ppo_mlp_bc"].segments(400, 64) == (400, 64)
    assert by_name["ppo_mlp"].segments(400, 64) == (0, 464)  # from scratch: all of it in RL
    assert [m.name for m in METHOD_TABLE if m.world_model] == ["sft", "sft_grpo", "fullseq_sft", "fullseq_grpo",
                                                              "direct_sft", "direct_grpo", "ppo_worldvln"]


def test_a_row_that_breaks_the_table_says_what_is_valid():
    with pytest.raises(ValueError, match=r"Method 'x': stage1='vae' is not valid; choose from \('wam'"):
        Method("x", "X", stage1="vae", learner="grpo", budget="demos_then_rl")
    with pytest.raises(ValueError, match=r"learner='sac' is not valid; choose from \('grpo', 'ppo', None\)"):
        Method("x", "X", stage1="wam", learner="sac", budget="demos_then_rl")
    with pytest.raises(ValueError, match="learner=None evaluates a stage-1 world model.*not 'bc'"):
        Method("x", "X", stage1="bc", learner=None, budget="demos")
    with pytest.raises(ValueError, match="budget='demos_then_rl' is not what stage1=None.*use budget='all_rl'"):
        Method("x", "X", stage1=None, learner="grpo", budget="demos_then_rl")
    assert Method("grpo_mlp", "GRPO MultiInputPolicy", stage1=None, learner="grpo", budget="all_rl").segments(4, 8) == (
        0, 12)


def test_report_rows_carry_the_tables_labels():
    config = CompareConfig(methods=("sft", "ppo_mlp"), seeds=(0,))
    results = [{"method": m, "seed": 0, "sr": 10.0, "ne": 5.0, "ndtw": 0.5, "wall_s": 1.0, "env_segments": 100,
                "curve": [[0, 10.0]], "classes": {}} for m in config.methods]
    report = {"config": dataclasses.asdict(config), "demo_segments": 40, "budget_segments": 40 + config.rl_timesteps,
              "summary": summarise(results), "baselines": []}
    text = format_report(report, LABELS)
    assert "| WorldVLN SFT | 10.0 +- 0.0 |" in text and "| PPO MultiInputPolicy | 10.0 +- 0.0 |" in text


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="choose from"):
        CompareConfig(methods=("sft", "dqn"))
    with pytest.raises(ValueError, match="suite="):
        CompareConfig(suite="city")
    with pytest.raises(ValueError, match="rl_timesteps=0"):
        CompareConfig(rl_timesteps=0)


def test_cli_options_come_from_compare_config_with_todays_names_and_defaults():
    from sb3_worldvln.cli import build_parser

    parser = build_parser(["compare"])
    sub = next(a for a in parser._actions if a.dest == "command").choices["compare"]
    options = {a.option_strings[0]: a for a in sub._actions}
    assert list(options) == ["-h", "--out", "--suite", "--methods", "--seeds", "--demo-episodes", "--sft-minutes",
                             "--preset", "--rl-timesteps", "--eval-episodes", "--curve-points", "--instructions",
                             "--eval-instructions", "--tokenizer", "--resolution", "--threads"]
    defaults = CompareConfig()
    args = parser.parse_args(["compare", "--seeds", "4", "5", "--resolution", "48", "--methods", "sft", "ppo_mlp"])
    from sb3_worldvln.experiments.compare import COMPARE_ARGS

    config = COMPARE_ARGS.build(args, height=args.resolution, width=args.resolution)
    assert config.seeds == (4, 5) and config.methods == ("sft", "ppo_mlp") and (config.height, config.width) == (48, 48)
    assert (config.demo_episodes, config.tokenizer, config.preset) == (defaults.demo_episodes, "hashed", "tiny")
    assert options["--tokenizer"].choices == ("hashed", "glove", "minilm")


def test_cli_bad_value_is_one_line_with_exit_2(capsys, tmp_path):
    from sb3_worldvln.cli import main

    assert main(["compare", "--out", str(tmp_path / "c"), "--demo-episodes", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "sb3-worldvln compare: error: demo_episodes=0 must be >= 1"
    assert not (tmp_path / "c").exists()
