"""The main job's smoke mode runs every stage and leaves what the README promises."""

import json

import cv2

from sb3_worldvln import GRPO
from sb3_worldvln.cli import main
from sb3_worldvln.experiments.demo import MIN_MAIN_STEPS, MODES, floor_note


def test_demo_smoke(tmp_path):
    assert main(["demo", "--out", str(tmp_path), "--smoke"]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    methods = [r["method"] for r in results["results"]]
    assert methods == ["sft", "sft_grpo", "ppo_mlp"]
    # Equal budgets: GRPO and PPO both spent at least the demonstrations plus the RL segments.
    budget = results["budget_segments"]
    assert all(r["env_segments"] >= budget for r in results["results"] if r["method"] != "sft")
    # Stage 1's steps are recorded with the methods that start from it (the smoke mode's cap: 3).
    assert {r["method"]: r["stage1_main_steps"] for r in results["results"]} == {"sft": 3, "sft_grpo": 3, "ppo_mlp": 0}
    baselines = {b["policy"]: b["sr"] for b in results["baselines"]}
    assert baselines["oracle"] == 100.0 and baselines["hover"] == 0.0
    report = (tmp_path / "report.md").read_text()
    assert "| WorldVLN SFT + GRPO |" in report and "| oracle (baseline) | 100.0 |" in report
    model = GRPO.load(tmp_path / "model.zip")
    assert model.policy.config.height == 32
    language = json.loads((tmp_path / "language.json").read_text())
    assert set(language) == {"sft", "sft_grpo"} and all(set(r) == {"open", "heldout"} for r in language.values())
    assert all(0 <= sr <= 100 for r in language.values() for sr in r.values())
    for name in ("frames.png", "trajectories.png", "curves.png"):
        img = cv2.imread(str(tmp_path / name))
        assert img is not None and img.std() > 10
    # A second run resumes: every finished part is reused, the results are the same.
    assert main(["demo", "--out", str(tmp_path), "--smoke"]) == 0
    again = json.loads((tmp_path / "results.json").read_text())
    assert [r["sr"] for r in again["results"]] == [r["sr"] for r in results["results"]]


def test_the_default_demo_says_when_its_floor_of_steps_not_its_clock_decided_stage_one():
    config = MODES["default"]
    assert config.sft_overrides["min_main_steps"] == MIN_MAIN_STEPS
    def report(steps):
        return {"summary": {"sft": {"stage1_main_steps": steps}}}
    note = floor_note(report(MIN_MAIN_STEPS), config)
    assert note.startswith(f"note: stage 1 trained only its floor of {MIN_MAIN_STEPS} main steps, past its 4-minute")
    assert floor_note(report(2897), config) is None
    assert floor_note(report(3), MODES["smoke"]) is None  # no floor: the smoke mode caps its steps
