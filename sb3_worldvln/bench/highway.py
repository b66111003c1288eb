"""``sb3-worldvln bench highway``: GRPO + WorldVLNPolicy against PPO (``MultiInputPolicy``) on the
instruction-conditioned highway-env tasks, at equal env segments, success rate per instruction type.

For every task x algo x seed: train for ``--timesteps`` env segments (one segment = one ``step`` of
one sub-env, K waypoints), then run the trained policy deterministically on the fixed test episodes
``0 .. --eval-episodes - 1``, the same for every run. Two references on the same episodes bound the
range: uniform random waypoints (``random``, one run per seed) and the env's expert
(``info["expert_action"]``, one run). Each finished run is written to ``--out/<task>_<algo>_s<seed>.json``
and skipped on a rerun with the same settings, so a long sweep can be resumed.

Both learners get the same rollout size (``n_steps`` x ``n_envs`` segments), minibatch size, epochs
and learning rate; GRPO additionally sees the expert segments through its trajectory reward (that is
the algorithm), PPO learns from the env reward alone.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch as th

from sb3_worldvln.bench.common import print_table, write_json
from sb3_worldvln.episodes import OraclePolicy, RandomPolicy, run_episodes
from sb3_worldvln.io import atomic_write_text

TASKS = ("worldvln/HighwayInstruct-v0", "worldvln/ParkingInstruct-v0")
LEARNERS = ("grpo", "ppo")
REFERENCES = ("random", "expert")
# Display order of the instruction types (the env's class_id values).
CLASS_ORDER = ("lane_left", "lane_right", "keep_lane", "overtake", "follow", "exit", "park_top", "park_bottom")
EVAL_SPLIT = "test"


@dataclass
class HighwayBenchConfig:
    """Settings shared by every run of the sweep (a finished run is reused only if they match).

    :param timesteps: env segments of training per run (>= 1), the same for both learners; learning
        stops at the first rollout end at or past it, the record says how many ran.
    :param n_envs: sub-envs of the DummyVecEnv (a multiple of ``group_size``).
    :param group_size: GRPO's G, members per episode group (>= 2).
    :param n_steps: segments per sub-env per rollout, both learners (>= 1; GRPO's longest group
        episode, so at least the env's ``max_segments`` = 10 to never cut one).
    :param batch_size: minibatch size in segments (>= 1).
    :param n_epochs: passes over each rollout (>= 1).
    :param learning_rate: Adam learning rate of both learners (> 0).
    :param eval_episodes: test-split episodes 0 .. N - 1 every run is scored on (>= 1).
    :param preset: WorldVLN model preset of the GRPO policy ("tiny", "small", "base").
    :param height: H of the observed frames (px, >= 16).
    :param width: W of the observed frames (px, >= 16).
    """

    timesteps: int = 1920
    n_envs: int = 8
    group_size: int = 4
    n_steps: int = 10
    batch_size: int = 40
    n_epochs: int = 4
    learning_rate: float = 3e-4
    eval_episodes: int = 30
    preset: str = "tiny"
    height: int = 32
    width: int = 32

    def __post_init__(self) -> None:
        for name, low in (("timesteps", 1), ("n_envs", 1), ("group_size", 2), ("n_steps", 1),
                          ("batch_size", 1), ("n_epochs", 1), ("eval_episodes", 1), ("height", 16),
                          ("width", 16)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name}={value!r} must be an integer >= {low}")
        if self.n_envs % self.group_size:
            raise ValueError(f"n_envs={self.n_envs} must be a multiple of group_size={self.group_size}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate={self.learning_rate!r} must be > 0")
        if self.preset not in ("tiny", "small", "base"):
            raise ValueError(f"preset={self.preset!r} must be one of 'tiny', 'small', 'base'")


# ----------------------------------------------------------------------------------------- envs
def _make_env(task: str, height: int, width: int):
    # Imported here: a fresh (e.g. subprocess) interpreter has not registered the ids yet.
    import gymnasium as gym

    import sb3_worldvln.envs  # noqa: F401  (registers the worldvln/ ids)

    return gym.make(task, height=height, width=width)


def make_vec_env(task: str, config: HighwayBenchConfig):
    """A DummyVecEnv of ``config.n_envs`` copies of ``task`` (each a Monitor, so SB3 logs episodes)."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    def factory() -> Any:
        return Monitor(_make_env(task, config.height, config.width))

    return DummyVecEnv([factory] * config.n_envs)


# ------------------------------------------------------------------------------------ learners
def make_model(algo: str, env, config: HighwayBenchConfig, seed: int):
    """GRPO with the WorldVLN policy or PPO with SB3's MultiInputPolicy, same rollout geometry.

    PPO's frames and instruction ids are scaled to [0, 1] (:data:`~sb3_worldvln.mlp_baseline.MLP_POLICY_KWARGS`):
    SB3 does not treat a (T, H, W, 3) history as an image, so unscaled it would feed raw 0-255 pixels
    and 0-4095 ids into the MLP.
    """
    common = dict(learning_rate=config.learning_rate, n_steps=config.n_steps, batch_size=config.batch_size,
                  n_epochs=config.n_epochs, seed=seed, device="cpu", verbose=0)
    if algo == "grpo":
        from sb3_worldvln.grpo.grpo import GRPO

        return GRPO("WorldVLNPolicy", env, group_size=config.group_size,
                    policy_kwargs=dict(preset=config.preset), **common)
    if algo == "ppo":
        from stable_baselines3 import PPO

        from sb3_worldvln.mlp_baseline import MLP_POLICY_KWARGS

        return PPO("MultiInputPolicy", env, policy_kwargs=MLP_POLICY_KWARGS, **common)
    raise ValueError(f"algo={algo!r} is not a learner; valid: {LEARNERS}")


# ---------------------------------------------------------------------------------- evaluation
def evaluate(task: str, policy, config: HighwayBenchConfig) -> dict[str, Any]:
    """Run ``policy`` (an :func:`~sb3_worldvln.episodes.run_episodes` policy: ``act(obs, infos)``, or an
    SB3 model, deterministic) on test episodes 0 .. ``eval_episodes`` - 1, one after another in one env.

    :return: ``sr`` (% of episodes with ``info["success"]``), ``classes`` {class_id: SR %},
        ``class_counts`` {class_id: episodes}, ``collision`` (% of episodes that crashed) and
        ``segments`` (segments run).
    """
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: _make_env(task, config.height, config.width)])
    try:
        records = run_episodes(policy, venv, [{"episode_id": i, "split": EVAL_SPLIT}
                                              for i in range(config.eval_episodes)],
                               extras=lambda info: {"collision": info["metrics"]["collision"]})
    finally:
        venv.close()
    outcomes: dict[str, list[float]] = defaultdict(list)
    for record in records:
        outcomes[record["class_id"]].append(float(record["success"]))
    return {
        "sr": 100.0 * float(np.mean([r["success"] for r in records])),
        "classes": {c: 100.0 * float(np.mean(v)) for c, v in _ordered(outcomes).items()},
        "class_counts": {c: len(v) for c, v in _ordered(outcomes).items()},
        "collision": 100.0 * float(np.mean([r["collision"] for r in records])),
        "segments": sum(r["length"] for r in records),
    }


def _ordered(by_class: dict[str, Any]) -> dict[str, Any]:
    rank = {c: i for i, c in enumerate(CLASS_ORDER)}
    return {c: by_class[c] for c in sorted(by_class, key=lambda c: (rank.get(c, len(rank)), c))}


# ----------------------------------------------------------------------------------------- runs
def run_one(task: str, algo: str, seed: int, config: HighwayBenchConfig) -> dict[str, Any]:
    """Train (learners) and evaluate one task x algo x seed; the JSON record of the run.

    :param algo: ``"grpo"``, ``"ppo"``, or a reference: ``"random"``, ``"expert"`` (no training).
    :return: ``task``, ``algo``, ``seed``, ``timesteps`` (segments actually trained, 0 for
        references), ``sr``, ``classes``, ``class_counts``, ``collision``, ``train_s``, ``eval_s``,
        ``wall_s`` (s) and ``config``.
    """
    start = time.perf_counter()
    timesteps = 0
    if algo in LEARNERS:
        th.manual_seed(seed)
        env = make_vec_env(task, config)
        try:
            model = make_model(algo, env, config, seed)
            model.learn(config.timesteps)
            timesteps = int(model.num_timesteps)
        finally:
            env.close()
        policy: Any = model
    elif algo == "random":
        policy = RandomPolicy(seed)
    elif algo == "expert":
        policy = OraclePolicy()
    else:
        raise ValueError(f"algo={algo!r} is not valid; choose one of {LEARNERS + REFERENCES}")
    train_s = time.perf_counter() - start
    result = evaluate(task, policy, config)
    wall_s = time.perf_counter() - start
    return {"task": task, "algo": algo, "seed": seed, "timesteps": timesteps, **result,
            "train_s": train_s, "eval_s": wall_s - train_s, "wall_s": wall_s, "config": asdict(config)}


def record_path(out: str, task: str, algo: str, seed: int) -> str:
    name = task.split("/")[-1].removesuffix("-v0").lower()
    return os.path.join(out, f"{name}_{algo}_s{seed}.json")


def load_or_run(out: str | None, task: str, algo: str, seed: int, config: HighwayBenchConfig) -> dict:
    """The stored record of this run if it was made with ``config``, else run it (and store it)."""
    path = record_path(out, task, algo, seed) if out else None
    if path and os.path.exists(path):
        with open(path) as f:
            record = json.load(f)
        if record.get("config") == asdict(config):
            print(f"reusing {path}")
            return record
    record = run_one(task, algo, seed, config)
    if path:
        atomic_write_text(path, json.dumps(record, indent=2))
    print(f"{task} {algo} seed {seed}: SR {record['sr']:.1f}% in {record['wall_s']:.0f} s")
    return record


# ---------------------------------------------------------------------------------- aggregation
def aggregate(records: Sequence[dict]) -> list[dict]:
    """Mean and population std over seeds of SR, per-class SR and wall time, per task x algo.

    :return: one row per (task, algo) in first-seen order: ``task``, ``algo``, ``seeds``,
        ``timesteps`` (mean), ``sr_mean``, ``sr_std``, ``classes`` {class_id: (mean, std)},
        ``class_counts`` (of the first run: every run has the same episodes), ``wall_s`` (mean).
    """
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in records:
        groups[(r["task"], r["algo"])].append(r)
    rows = []
    for (task, algo), runs in groups.items():
        sr = np.array([r["sr"] for r in runs], dtype=np.float64)
        names = _ordered({c: None for r in runs for c in r["classes"]})
        classes = {}
        for c in names:
            values = np.array([r["classes"][c] for r in runs if c in r["classes"]], dtype=np.float64)
            classes[c] = (float(values.mean()), float(values.std()))
        rows.append({"task": task, "algo": algo, "seeds": len(runs),
                     "timesteps": float(np.mean([r["timesteps"] for r in runs])),
                     "sr_mean": float(sr.mean()), "sr_std": float(sr.std()), "classes": classes,
                     "class_counts": runs[0].get("class_counts", {}),
                     "wall_s": float(np.mean([r["wall_s"] for r in runs]))})
    return rows


def markdown_table(rows: Sequence[dict]) -> str:
    """One markdown table per task: a row per algo, SR and per-class SR as mean +- std over seeds."""
    blocks = []
    for task in dict.fromkeys(r["task"] for r in rows):
        task_rows = [r for r in rows if r["task"] == task]
        names = list(_ordered({c: None for r in task_rows for c in r["classes"]}))
        header = ["algo", "seeds", "segments", "SR %", *names, "wall s"]
        lines = [f"**{task}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for r in task_rows:
            cells = [r["algo"], str(r["seeds"]), f"{r['timesteps']:.0f}", _pm(r["sr_mean"], r["sr_std"])]
            cells += [_pm(*r["classes"][c]) if c in r["classes"] else "" for c in names]
            cells.append(f"{r['wall_s']:.0f}")
            lines.append("| " + " | ".join(cells) + " |")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _pm(mean: float, std: float) -> str:
    return f"{mean:.1f} ± {std:.1f}"


def write_report(out: str, rows: Sequence[dict], config: HighwayBenchConfig, command: str) -> str:
    counts: dict[str, dict[str, int]] = defaultdict(dict)
    for r in rows:
        counts[r["task"]].update(r["class_counts"])
    episodes = "; ".join(f"{task}: " + ", ".join(f"{c} {n}" for c, n in by_class.items())
                         for task, by_class in counts.items())
    text = "\n".join([
        "# Highway-env tasks: GRPO + WorldVLNPolicy vs PPO (MultiInputPolicy)",
        "",
        f"Command: `{command}`",
        "",
        f"Each learner trains for {config.timesteps} env segments (K = 8 waypoints each) with "
        f"{config.n_envs} DummyVecEnv sub-envs, rollouts of {config.n_steps} x {config.n_envs} segments, "
        f"minibatch {config.batch_size}, {config.n_epochs} epochs, lr {config.learning_rate:g}; GRPO groups of "
        f"{config.group_size}, WorldVLN preset `{config.preset}`; frames {config.height} x {config.width}. "
        f"SR (%) on test episodes 0-{config.eval_episodes - 1} (deterministic actions), mean ± std over "
        "seeds; `random` = uniform random waypoints, `expert` = the env's `expert_action`. PPO's frames "
        "and instruction ids are scaled to [0, 1] (`MLP_POLICY_KWARGS`), as in the drone comparison.",
        "",
        f"Test episodes per instruction type: {episodes}.",
        "",
        markdown_table(rows),
        "",
    ])
    path = os.path.join(out, "report.md")
    atomic_write_text(path, text)
    return path


# ------------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = HighwayBenchConfig()
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--algos", nargs="+", default=list(LEARNERS), choices=LEARNERS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--timesteps", type=int, default=defaults.timesteps,
                        help="env segments of training per run, both algos (default: %(default)s)")
    parser.add_argument("--n-envs", type=int, default=defaults.n_envs)
    parser.add_argument("--group-size", type=int, default=defaults.group_size)
    parser.add_argument("--n-steps", type=int, default=defaults.n_steps)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--n-epochs", type=int, default=defaults.n_epochs)
    parser.add_argument("--lr", type=float, default=defaults.learning_rate)
    parser.add_argument("--eval-episodes", type=int, default=defaults.eval_episodes,
                        help="test episodes 0..N-1 every run is scored on (default: %(default)s)")
    parser.add_argument("--preset", default=defaults.preset, choices=("tiny", "small", "base"))
    parser.add_argument("--height", type=int, default=defaults.height)
    parser.add_argument("--width", type=int, default=defaults.width)
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default: %(default)s)")
    parser.add_argument("--no-references", action="store_true", help="skip the random and expert rows")
    parser.add_argument("--out", default=None, help="folder of the per-run JSONs and report.md (resumable)")


def run(args: argparse.Namespace) -> int:
    th.set_num_threads(args.threads)
    config = HighwayBenchConfig(
        timesteps=args.timesteps, n_envs=args.n_envs, group_size=args.group_size, n_steps=args.n_steps,
        batch_size=args.batch_size, n_epochs=args.n_epochs, learning_rate=args.lr,
        eval_episodes=args.eval_episodes, preset=args.preset, height=args.height, width=args.width,
    )
    plan = []
    for task in args.tasks:
        if not args.no_references:
            plan += [(task, "random", s) for s in args.seeds] + [(task, "expert", args.seeds[0])]
        plan += [(task, algo, s) for algo in args.algos for s in args.seeds]
    records = [load_or_run(args.out, task, algo, seed, config) for task, algo, seed in plan]
    rows = aggregate(records)
    print(markdown_table(rows))
    flat = [{"task": r["task"], "algo": r["algo"], "seeds": r["seeds"], "timesteps": r["timesteps"],
             "sr_mean": r["sr_mean"], "sr_std": r["sr_std"], "wall_s": r["wall_s"]} for r in rows]
    print()
    print_table(flat, ["task", "algo", "seeds", "timesteps", "sr_mean", "sr_std", "wall_s"])
    if args.out:
        write_json(os.path.join(args.out, "results.json"), records)
        print(f"wrote {write_report(args.out, rows, config, _command(args))}")
    write_json(getattr(args, "json", None), records)
    return 0


def _command(args: argparse.Namespace) -> str:
    parts = ["sb3-worldvln bench highway", "--tasks", *args.tasks, "--algos", *args.algos,
             "--seeds", *map(str, args.seeds), "--timesteps", str(args.timesteps), "--n-envs", str(args.n_envs),
             "--eval-episodes", str(args.eval_episodes), "--preset", args.preset, "--height", str(args.height),
             "--width", str(args.width), "--threads", str(args.threads)]
    if args.out:
        parts += ["--out", args.out]
    return " ".join(parts)
