"""``sb3-worldvln demo``: the main job, end to end on the embedded simulator.

Collects oracle demonstrations, trains a tiny WorldVLN policy with stage 1 (supervised), runs a
short GRPO stage from it and a PPO ``MultiInputPolicy`` baseline with the same environment-segment
budget, evaluates all of them beside the oracle, hover and random baselines on the UAVFlow test split,
and writes into ``--out``: ``model.zip`` (the final GRPO model: ``GRPO.load`` and ``sb3-worldvln eval``
read it), ``report.md``, ``results.json``, ``curves.png`` (validation SR against environment
segments), ``frames.png`` (what the policy sees), ``trajectories.png`` (top-down paths) and
``language.json`` (the stage-1 and GRPO models' SR on Open-train and held-out phrasings of the same
test episodes, printed beside their Fixed SR). It is a
small :mod:`sb3_worldvln.experiments.compare` run; ``--full`` runs the full comparison behind docs/comparison.md's
figures (every method, three seeds) and ``--smoke`` a seconds-long check of the whole pipeline.
Interrupted runs resume: finished parts in ``--out`` are reused.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time

import cv2
import numpy as np

from sb3_worldvln.envs.aerial_vln import AerialVLNEnv
from sb3_worldvln.envs.tasks import get_scene
from sb3_worldvln.envs.topdown import AGENT_RGB, OTHER_RGB, REFERENCE_RGB, draw_topdown
from sb3_worldvln.experiments.compare import LABELS, METHODS, CompareConfig, Comparison
from sb3_worldvln.experiments.compare_report import format_report
from sb3_worldvln.io import atomic_write_png, atomic_write_text

SUITES = ("uavflow", "indoor")
LANGUAGE_STYLES = ("open", "heldout")
DEMO_METHODS = ("sft", "sft_grpo", "ppo_mlp")
# Stage 1's main phase trains at least this many steps even past its 4 minutes: an idle 2-core machine
# fits about 2,900 into them, and a busy one would otherwise report a barely trained model as the result.
MIN_MAIN_STEPS = 2000
MODES = {
    # About 6 minutes on an idle 2-core CPU, peak memory about 1 GB.
    "default": CompareConfig(methods=DEMO_METHODS, seeds=(0,), demo_episodes=1000, sft_minutes=4.0,
                             sft_overrides={"min_main_steps": MIN_MAIN_STEPS},
                             rl_timesteps=3072, eval_episodes=100, curve_points=3, curve_episodes=40),
    # The comparison behind docs/comparison.md's figures.
    "full": CompareConfig(methods=METHODS, seeds=(0, 1, 2)),
    # Seconds: every stage runs, nothing learns (CI).
    "smoke": CompareConfig(methods=DEMO_METHODS, seeds=(0,), demo_episodes=8, sft_minutes=0.1,
                           sft_overrides={"max_steps": {"tokenizer": 3, "teacher": 2, "align": 2, "main": 3},
                                          "batch_size": 4, "tokenizer_batch_size": 2},
                           rl_timesteps=64, n_envs=8, eval_episodes=6, curve_points=1, curve_episodes=4,
                           grpo_kwargs=dict(n_steps=4, batch_size=16, n_epochs=1),
                           ppo_kwargs=dict(n_steps=4, batch_size=16, n_epochs=1)),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo_out", help="output folder (default: %(default)s)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--full", action="store_const", const="full", dest="mode",
                      help="the full comparison behind docs/comparison.md's figures (hours)")
    mode.add_argument("--smoke", action="store_const", const="smoke", dest="mode",
                      help="seconds: every stage runs on tiny budgets (CI)")
    parser.set_defaults(mode="default")


def run(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    config = MODES[args.mode]
    report = Comparison(config, args.out).run()
    grpo = os.path.join(args.out, "runs", "sft_grpo", "seed0", "model.zip")
    shutil.copyfile(grpo, os.path.join(args.out, "model.zip"))
    _write_pictures(args.out)
    print("\n" + format_report(report, LABELS))
    print("\n" + format_language(report, language_rows(args.out, config)))
    note = floor_note(report, config)
    if note:
        print("\n" + note)
    print(f"\nwrote {args.out}/model.zip, report.md, results.json, curves.png, frames.png, trajectories.png "
          f"in {time.perf_counter() - start:.0f} s")
    return 0


def floor_note(report: dict, config: CompareConfig) -> str | None:
    """The line that says stage 1's clock ran out before its floor of main steps (a busy or slow
    machine: the floor, not the minutes, decided how much it trained), or None."""
    floor = config.sft_overrides.get("min_main_steps")
    steps = report["summary"]["sft"]["stage1_main_steps"]
    if not floor or steps > floor:
        return None
    return (f"note: stage 1 trained only its floor of {floor} main steps, past its {config.sft_minutes:g}-minute "
            "budget (an idle 2-core machine trains about 2,900): this machine was busy or slow, so expect a "
            "lower SR than the README's table")


def language_rows(out: str, config: CompareConfig) -> dict[str, dict[str, float]]:
    """Test SR of the demo's stage-1 and GRPO models on the Open-train and held-out phrasings of the
    same episodes as the report's Fixed table (written to ``language.json``, reused on a rerun): how
    much of what they learned from Fixed instructions carries over to other wording."""
    from sb3_worldvln.checkpoints import load_model
    from sb3_worldvln.envs.spaces import interface_fields
    from sb3_worldvln.evaluation import SB3Policy, evaluate

    path = os.path.join(out, "language.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    rows = {}
    for method in ("sft", "sft_grpo"):
        model = load_model(os.path.join(out, "runs", method, "seed0", "model.zip"))
        fields = interface_fields(model.observation_space, model.action_space)
        rows[method] = {style: evaluate(SB3Policy(model), config.suite, config.eval_split, style,
                                        episodes=config.eval_episodes, progress=False, **fields).summary()["sr"]
                        for style in LANGUAGE_STYLES}
    atomic_write_text(path, json.dumps(rows, indent=2) + "\n")
    return rows


def format_language(report: dict, rows: dict[str, dict[str, float]]) -> str:
    """One markdown table: each model's SR on Fixed (from ``report``), Open-train and held-out phrasings."""
    lines = ["| model | Fixed SR % | Open-train SR % | held-out SR % |", "|---|---|---|---|"]
    for method, sr in rows.items():
        lines.append(f"| {method} | {report['summary'][method]['sr']:.1f} | {sr['open']:.1f} | {sr['heldout']:.1f} |")
    return "\n".join(lines)


def _write_pictures(out: str, per_suite: int = 3) -> None:
    """frames.png: the 9-frame observation after one oracle segment, for a few episodes per suite.
    trajectories.png: the reference (green), random (blue) and oracle (red) paths, top-down."""
    strips, maps = [], []
    for suite in SUITES:
        env = AerialVLNEnv(suite=suite, height=96, width=96)
        for episode_id in range(per_suite):
            options = {"episode_id": episode_id, "split": "test"}
            _, info = env.reset(options=options)
            obs, *_ = env.step(info["expert_action"])
            strips.append(_caption(np.concatenate(list(obs["frames"]), axis=1), info["instruction_text"]))
            maps.append(_paths_picture(env, options))
    atomic_write_png(os.path.join(out, "frames.png"), np.concatenate(strips, axis=0))
    rows = [np.concatenate(maps[i:i + per_suite], axis=1) for i in range(0, len(maps), per_suite)]
    atomic_write_png(os.path.join(out, "trajectories.png"), np.concatenate(rows, axis=0))


def _paths_picture(env: AerialVLNEnv, options: dict) -> np.ndarray:
    paths = {}
    rng = np.random.default_rng(0)
    for name in ("oracle", "random"):
        _, info = env.reset(options=options)
        done = False
        while not done:
            action = info["expert_action"] if name == "oracle" else rng.uniform(-1, 1, env.action_space.shape)
            _, _, terminated, truncated, info = env.step(action.astype(np.float32))
            done = terminated or truncated
        paths[name] = env.core.slots[0].trajectory
    episode = env.episode
    scene = get_scene(episode.suite, episode.scene_seed)
    drawn = [(episode.reference, REFERENCE_RGB), (np.asarray(paths["random"]), OTHER_RGB),
             (np.asarray(paths["oracle"]), AGENT_RGB)]
    img = draw_topdown(scene, episode.goal, drawn, size=256)
    return _caption(img, info["instruction_text"])


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    band = np.full((22, img.shape[1], 3), 255, np.uint8)
    cv2.putText(band, text[: img.shape[1] // 7], (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([band, img], axis=0)

