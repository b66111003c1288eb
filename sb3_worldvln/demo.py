"""``sb3-worldvln demo``: the simulator end to end in about a minute.

Builds the batched envs of both suites, runs the oracle, hover and random policies over episodes of
the test splits, prints the paper-style SR tables and writes, into ``--out``: ``results.json``,
``report.md``, ``frames.png`` (what the policy sees) and ``trajectories.png`` (top-down paths).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import cv2
import numpy as np

from sb3_worldvln import evaluation as ev
from sb3_worldvln.envs.aerial_vln import AerialVLNEnv
from sb3_worldvln.envs.tasks import get_scene
from sb3_worldvln.envs.topdown import AGENT_RGB, OTHER_RGB, REFERENCE_RGB, draw_topdown
from sb3_worldvln.io import atomic_write_bytes, atomic_write_text

SUITES = ("uavflow", "indoor")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo_out", help="output folder (default: %(default)s)")
    parser.add_argument("--episodes", type=int, default=40, help="test episodes per suite (default: %(default)s)")
    parser.add_argument("--n-envs", type=int, default=16, help="episodes simulated side by side")


def run(args: argparse.Namespace) -> int:
    os.makedirs(args.out, exist_ok=True)
    start = time.perf_counter()
    summaries = {suite: [] for suite in SUITES}
    for suite in SUITES:
        for policy in (ev.OraclePolicy(), ev.HoverPolicy(), ev.RandomPolicy(seed=0)):
            result = ev.evaluate(policy, suite, "test", episodes=args.episodes, n_envs=args.n_envs)
            summaries[suite].append(result.summary())
    report = ["# sb3-worldvln demo: the simulator with its baselines", ""]
    for suite in SUITES:
        report += [f"## {suite} test split, SR % per class", "", ev.format_table(summaries[suite]), ""]
    report += ["## Overall", "", ev.format_overview([s for suite in SUITES for s in summaries[suite]]), ""]
    text = "\n".join(report)
    print("\n" + text)
    atomic_write_text(os.path.join(args.out, "report.md"), text)
    atomic_write_text(os.path.join(args.out, "results.json"), json.dumps(summaries, indent=2))
    _write_pictures(args.out)
    print(f"\nwrote {args.out}/report.md, results.json, frames.png, trajectories.png "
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
    _save_png(os.path.join(out, "frames.png"), np.concatenate(strips, axis=0))
    rows = [np.concatenate(maps[i:i + per_suite], axis=1) for i in range(0, len(maps), per_suite)]
    _save_png(os.path.join(out, "trajectories.png"), np.concatenate(rows, axis=0))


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


def _save_png(path: str, rgb: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    atomic_write_bytes(path, data.tobytes())
