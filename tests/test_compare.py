"""The comparison's aggregation, verdicts and report, on hand-made results."""

import pytest

from sb3_worldvln.experiments.compare import CompareConfig, claims, format_report, summarise


def _result(method, seed, sr, ne=5.0, classes=None):
    classes = classes or {"shift": {"n": 2, "sr": sr}}
    return {"method": method, "seed": seed, "sr": sr, "ne": ne, "ndtw": 0.5, "wall_s": 10.0 * (seed + 1),
            "env_segments": 100, "curve": [[0, 0.0], [100, sr]], "classes": classes}


def test_summary_is_mean_and_std_over_seeds():
    summary = summarise([_result("sft", 0, 10.0), _result("sft", 1, 30.0), _result("ppo_mlp", 0, 5.0)])
    assert summary["sft"]["sr"] == 20.0 and summary["sft"]["sr_std"] == 10.0  # population std of 10, 30
    assert summary["sft"]["seeds"] == 2 and summary["sft"]["wall_s"] == 15.0
    assert summary["sft"]["classes"] == {"shift": 20.0} and summary["sft"]["sr_by_seed"] == {0: 10.0, 1: 30.0}
    assert summary["ppo_mlp"]["sr_std"] == 0.0


def test_claims_pair_the_gaps_by_seed():
    def summary(a, b):
        return {"sft_grpo": {"sr": sum(a) / len(a), "sr_by_seed": dict(enumerate(a))},
                "sft": {"sr": sum(b) / len(b), "sr_by_seed": dict(enumerate(b))}}

    # Seed spreads of 15 points, but GRPO is 3-5 points above its own start in every seed.
    assert "**confirmed**" in claims(summary([23, 38, 53], [20, 34, 48]))[-1]
    assert "gap +4.0 +- 0.8 over 3 seeds, positive in 3" in claims(summary([23, 38, 53], [20, 34, 48]))[-1]
    assert "**mixed**" in claims(summary([20, 40, 50], [20.5, 30, 40]))[-1]  # one seed lower
    assert "**mixed**" in claims(summary([20.5, 30.5, 52], [20, 30, 40]))[-1]  # one big gap: mean 4.3 < std 5.4
    assert "**not confirmed**" in claims(summary([10, 12, 14], [20, 21, 25]))[-1]
    assert len(claims({"sft": {"sr": 1, "sr_by_seed": {0: 1}}})) == 2  # only the header: no pair to judge
    assert "1 common seed: not judged** (30.0 vs 20.0 SR; gap +10.0)" in claims(summary([30], [20]))[-1]
    apart = {"sft_grpo": {"sr": 30, "sr_by_seed": {0: 30}}, "sft": {"sr": 20, "sr_by_seed": {1: 20}}}
    assert "0 common seeds: not judged" in claims(apart)[-1]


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
