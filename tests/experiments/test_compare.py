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
