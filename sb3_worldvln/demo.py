"""``sb3-worldvln demo``: the main job, end to end on the embedded simulator.

Collects oracle demonstrations, trains a tiny WorldVLN policy with stage 1 (supervised), runs a
short GRPO stage from it and a PPO ``MultiInputPolicy`` baseline with the same environment-segment
budget, evaluates all of them beside the oracle, hover and random baselines on the UAVFlow test split,
and writes into ``--out``: ``model.zip`` (the final GRPO model: ``GRPO.load`` and ``sb3-worldvln eval``
read it), ``report.md``, ``results.json``, ``curves.png`` (validation SR against environment
segments), ``frames.png`` (what the policy sees) and ``trajectories.png`` (top-down paths). It is a
small :mod:`sb3_worldvln.compare` run; ``--full`` runs the full comparison behind docs/comparison.md's
figures (every method, three seeds) and ``--smoke`` a seconds-long check of the whole pipeline.
Interrupted runs resume: finished parts in ``--out`` are reused.
"""

from __future__ import annotations

import argparse
import os
import shutil
import time

import cv2
import numpy as np

from sb3_worldvln.compare import METHODS, CompareConfig, Comparison, format_report
from sb3_worldvln.envs.aerial_vln import AerialVLNEnv
from sb3_worldvln.envs.tasks import get_scene
from sb3_worldvln.envs.topdown import AGENT_RGB, OTHER_RGB, REFERENCE_RGB, draw_topdown
from sb3_worldvln.io import atomic_write_png

SUITES = ("uavflow", "indoor")
DEMO_METHODS = ("sft", "sft_grpo", "ppo_mlp")
MODES = {
    # About 6 minutes on a 2-core CPU, peak memory about 1 GB.
    "default": CompareConfig(methods=DEMO_METHODS, seeds=(0,), demo_episodes=1000, sft_minutes=4.0,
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
    report = Comparison(MODES[args.mode], args.out).run()
    grpo = os.path.join(args.out, "runs", "sft_grpo", "seed0", "model.zip")
    shutil.copyfile(grpo, os.path.join(args.out, "model.zip"))
    _write_pictures(args.out)
    print("\n" + format_report(report))
    print(f"\nwrote {args.out}/model.zip, report.md, results.json, curves.png, frames.png, trajectories.png "
          f"in {time.perf_counter() - start:.0f} s")
    return 0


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

