"""The comparison's aggregation, verdicts, report and curves, on hand-made results."""

import cv2
import numpy as np

from sb3_worldvln.experiments.compare_report import claims, curves_png, format_report, summarise

LABELS = {"sft": "Stage one", "ppo_mlp": "From scratch"}


def _result(method, seed, sr, ne=5.0, classes=None, curve=None):
    classes = classes or {"shift": {"n": 2, "sr": sr}}
    return {"method": method, "seed": seed, "sr": sr, "ne": ne, "ndtw": 0.5, "wall_s": 10.0 * (seed + 1),
            "env_segments": 100, "stage1_main_steps": 0 if method == "ppo_mlp" else 1000 + 2 * seed,
            "curve": curve or [[0, 0.0], [100, sr]], "classes": classes}


def _config(**changes):
    config = {"suite": "uavflow", "methods": ["sft", "ppo_mlp"], "seeds": [0, 1], "demo_episodes": 8,
              "sft_minutes": 0.5, "preset": "tiny", "rl_timesteps": 64, "eval_split": "test", "eval_episodes": 6,
              "height": 32, "width": 32, "instructions": "fixed", "eval_instructions": "heldout"}
    return {**config, **changes}


def test_summary_is_mean_and_std_over_seeds():
    summary = summarise([_result("sft", 0, 10.0), _result("sft", 1, 30.0), _result("ppo_mlp", 0, 5.0)])
    assert summary["sft"]["sr"] == 20.0 and summary["sft"]["sr_std"] == 10.0  # population std of 10, 30
    assert summary["sft"]["seeds"] == 2 and summary["sft"]["wall_s"] == 15.0
    assert summary["sft"]["stage1_main_steps"] == 1001 and summary["ppo_mlp"]["stage1_main_steps"] == 0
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


def test_report_lists_methods_baselines_budget_and_classes_in_the_configs_order():
    results = [_result("ppo_mlp", 0, 5.0, classes={"turn": {"n": 1, "sr": 0.0}}), _result("sft", 0, 10.0),
               _result("sft", 1, 30.0), _result("ppo_mlp", 1, 7.0, classes={"turn": {"n": 1, "sr": 50.0}})]
    report = {"config": _config(), "demo_segments": 40, "budget_segments": 104, "results": results,
              "summary": summarise(results), "baselines": [{"policy": "hover", "sr": 0.0, "ne": 9.0, "ndtw": 0.1}]}
    text = format_report(report, LABELS)
    lines = text.splitlines()
    assert lines[0] == "# Comparison on uavflow (test split, 6 episodes)"
    assert lines[2].startswith("Budget per method: 104 environment segments (40 in 8 oracle demonstrations + 64 RL); "
                               "stage 1 0.5 min per variant; preset `tiny`, 32x32 frames; seeds [0, 1]; "
                               "instructions: trained on fixed, evaluated on heldout.")
    rows = [line for line in lines if line.startswith("| Stage one |") or line.startswith("| From scratch |")]
    assert rows == ["| Stage one | 20.0 +- 10.0 | 5.00 +- 0.00 | 0.500 | 100 | 1001 | 15 |",
                    "| From scratch | 6.0 +- 1.0 | 5.00 +- 0.00 | 0.500 | 100 | - | 15 |",
                    "| Stage one | 20 | nan |", "| From scratch | nan | 25 |"]  # classes: shift, turn
    assert "| hover (baseline) | 0.0 | 9.00 | 0.100 | - | - | - |" in lines and "| method | shift | turn |" in lines
    assert "Paper claims on this benchmark (SR gap paired by seed):" in lines  # no pair of these two: no claim
    # A method of the config without results is left out; one the config does not list is never shown.
    report["config"] = _config(methods=["ppo_mlp", "sft_grpo"])
    assert "Stage one" not in format_report(report, LABELS)


def test_curves_draw_every_method():
    results = [_result("sft", 0, 40.0, curve=[[40, 40.0]]),
               _result("ppo_mlp", 0, 5.0, curve=[[0, 0.0], [52, 20.0], [104, 60.0]])]
    image = cv2.imdecode(np.frombuffer(curves_png(results, LABELS), np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (540, 840, 3) and image.std() > 10  # 7 x 4.5 inches at 120 dpi
    alone = cv2.imdecode(np.frombuffer(curves_png(results[1:], LABELS), np.uint8), cv2.IMREAD_COLOR)
    assert (image != alone).any()  # the stage-1 point and its legend entry
