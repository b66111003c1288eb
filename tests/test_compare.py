"""The comparison's aggregation, verdicts and report, on hand-made results."""

import pytest

from sb3_worldvln.compare import CompareConfig, claims, format_report, summarise


def _result(method, seed, sr, ne=5.0, classes=None):
    classes = classes or {"shift": {"n": 2, "sr": sr}}
    return {"method": method, "seed": seed, "sr": sr, "ne": ne, "ndtw": 0.5, "wall_s": 10.0 * (seed + 1),
            "env_segments": 100, "curve": [[0, 0.0], [100, sr]], "classes": classes}


def test_summary_is_mean_and_std_over_seeds():
    summary = summarise([_result("sft", 0, 10.0), _result("sft", 1, 30.0), _result("ppo_mlp", 0, 5.0)])
    assert summary["sft"]["sr"] == 20.0 and summary["sft"]["sr_std"] == 10.0  # population std of 10, 30
    assert summary["sft"]["seeds"] == 2 and summary["sft"]["wall_s"] == 15.0
    assert summary["sft"]["classes"] == {"shift": 20.0}
    assert summary["ppo_mlp"]["sr_std"] == 0.0


def test_claims_need_a_gap_larger_than_the_spread():
    def summary(a, a_std, b, b_std):
        return {"sft_grpo": {"sr": a, "sr_std": a_std}, "sft": {"sr": b, "sr_std": b_std}}

    assert "**confirmed**" in claims(summary(30, 2, 20, 3))[-1]
    assert "**mixed**" in claims(summary(30, 6, 25, 3))[-1]  # gap 5 < spread 9
    assert "**not confirmed**" in claims(summary(10, 1, 20, 1))[-1]
    assert len(claims({"sft": {"sr": 1, "sr_std": 0}})) == 2  # only the header: no pair to judge
    one_seed = {"sft_grpo": {"sr": 30, "sr_std": 0, "seeds": 1}, "sft": {"sr": 20, "sr_std": 0, "seeds": 1}}
    assert "one seed, higher: not judged" in claims(one_seed)[-1]


def test_report_lists_methods_baselines_and_budget():
    config = CompareConfig(methods=("sft", "ppo_mlp"), seeds=(0, 1))
    results = [_result("sft", 0, 10.0), _result("sft", 1, 30.0), _result("ppo_mlp", 0, 5.0), _result("ppo_mlp", 1, 7.0)]
    report = {"config": vars(config), "demo_segments": 400, "budget_segments": 400 + config.rl_timesteps,
              "results": results, "summary": summarise(results),
              "baselines": [{"policy": "hover", "sr": 0.0, "ne": 9.0, "ndtw": 0.1}]}
    text = format_report(report)
    assert "| WorldVLN SFT | 20.0 +- 10.0 |" in text and "| PPO MultiInputPolicy | 6.0 +- 1.0 |" in text
    assert "| hover (baseline) | 0.0 |" in text and f"{400 + config.rl_timesteps} environment segments" in text


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="choose from"):
        CompareConfig(methods=("sft", "dqn"))
    with pytest.raises(ValueError, match="suite="):
        CompareConfig(suite="city")
    with pytest.raises(ValueError, match="rl_timesteps=0"):
        CompareConfig(rl_timesteps=0)
