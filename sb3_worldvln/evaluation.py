"""Benchmark protocol of the drone suites: run a policy over a fixed split and report paper-style tables.

UAV-Flow suite: SR (<= 3 m and <= 10 degrees), SR@1m, NE and nDTW per class, laid out like the
paper's Table 1. IndoorUAV suite: SR (< 0.5 m and < 45 degrees) and NDTW per difficulty.

The episodes run through the env-agnostic loop :func:`~sb3_worldvln.episodes.run_episodes` on the
batched ``AerialVLNVecEnv``; this module adds the suites' exact episode ids, builds each record from
the drone env's final info (metrics, end poses) and lays out the tables. Policies are those of
:mod:`sb3_worldvln.episodes` (``act(obs, infos) -> actions``): :class:`OraclePolicy`,
:class:`HoverPolicy`, :class:`RandomPolicy` and :class:`SB3Policy` for a trained model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from sb3_worldvln.envs import metrics
from sb3_worldvln.envs.config import EnvConfig
from sb3_worldvln.envs.spaces import observation_space
from sb3_worldvln.envs.tasks import INDOOR_DIFFICULTIES, UAVFLOW_CLASSES, episode_category, num_episodes
from sb3_worldvln.episodes import BASELINES, HoverPolicy, OraclePolicy, Policy, RandomPolicy, SB3Policy, run_episodes

__all__ = ["BASELINES", "EvalResult", "HoverPolicy", "OraclePolicy", "Policy", "RandomPolicy", "SB3Policy",
           "balanced_order", "evaluate", "format_overview", "format_table"]

SUITE_ALIASES = {"uavflow": "uavflow", "indoor": "indoor", "worldvln/UAVFlow-v0": "uavflow",
                 "worldvln/IndoorUAV-v0": "indoor"}
CLASS_TITLES = {
    "approach": "Approach", "retreat": "Retreat", "pass": "Pass", "land": "Land", "turn": "Turn",
    "move": "Move", "shift": "Shift", "rotate": "Rotate", "surround": "Surround", "ascend_descend": "A/D",
    "easy": "Easy", "medium": "Medium", "hard": "Hard",
}


@dataclass
class EvalResult:
    """Per-episode records and their aggregate for one policy on one split."""

    suite: str
    split: str
    instructions: str
    policy: str
    episodes: list[dict] = field(default_factory=list)

    @property
    def group_key(self) -> str:
        return "class_id" if self.suite == "uavflow" else "difficulty"

    def summary(self) -> dict:
        """JSON-ready summary: overall ``sr``, ``sr_1m``, ``position_ok``, ``yaw_ok`` (percent within each
        half of the success rule), ``ne``, ``ndtw`` and the same per class in ``classes``."""
        agg = metrics.aggregate(self.episodes, self.group_key)
        ndtw_key = "ndtw_weighted" if self.suite == "indoor" else "ndtw"

        def table_stats(s: dict) -> dict:
            return {"sr": s["sr"], "sr_1m": s["sr_1m"], "position_ok": s["position_ok"], "yaw_ok": s["yaw_ok"],
                    "ne": s["ne"], "ndtw": s[ndtw_key]}

        classes = {g: {"n": s["n"], **table_stats(s)} for g, s in agg["groups"].items()}
        return {
            "suite": self.suite, "split": self.split, "instructions": self.instructions, "policy": self.policy,
            "episodes": len(self.episodes), **table_stats(agg["overall"]), "sdtw": agg["overall"]["sdtw"],
            "classes": classes,
        }


def evaluate(policy: Policy, suite: str, split: str = "test", instructions: str = "fixed",
             episodes: int | Sequence[int] | None = None, n_envs: int = 16, progress: bool = True,
             name: str | None = None, **env_config) -> EvalResult:
    """Run ``policy`` once on each episode of a split.

    :param suite: ``"uavflow"`` or ``"indoor"`` (or their env ids).
    :param split: ``"val"`` or ``"test"`` (fixed sets), or ``"train"`` with explicit ids.
    :param instructions: a style of :data:`~sb3_worldvln.envs.instructions.STYLES` (``"fixed"``,
        ``"open"`` = the train phrasings, ``"heldout"`` = the held-out ones, ``"mixed"``) or a user
        instruction file.
    :param episodes: how many (the first N of the split, in a class-balanced order), an explicit list of
        ids, or None for the whole split.
    :param n_envs: episodes simulated side by side.
    :param env_config: :class:`~sb3_worldvln.envs.config.EnvConfig` fields (must match the model's).
    :raises ValueError: if ``policy`` wraps a model whose observation space is not this env's (another
        frame size, or instruction ids of another tokenizer, which would read as other words).
    """
    if suite not in SUITE_ALIASES:
        raise ValueError(f"suite={suite!r} is not valid; choose one of {sorted(SUITE_ALIASES)}")
    suite = SUITE_ALIASES[suite]
    ids = _episode_ids(suite, split, episodes)
    config = EnvConfig.from_kwargs(suite=suite, **env_config)
    model_space = getattr(getattr(policy, "model", None), "observation_space", None)
    if model_space is not None and model_space != observation_space(config):
        raise ValueError(f"the model's observation space {model_space} is not the env's {observation_space(config)}; "
                         "build the env from the model (sb3_worldvln.checkpoints.model_env_config)")
    n_envs = max(1, min(n_envs, len(ids)))
    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv  # here: SB3's VecEnv imports torch

    # The env's own split stays "train", so that its auto-resets (of sub-envs with no episode left) draw
    # train episodes, from a fixed seed so that even those ignored episodes repeat; every evaluated
    # episode names its split and id.
    venv = AerialVLNVecEnv(n_envs, suite=suite, split="train", instructions=instructions, **env_config)
    venv.seed(0)
    result = EvalResult(suite, split, instructions, name or getattr(policy, "name", type(policy).__name__))
    records = run_episodes(policy, venv, [{"episode_id": i, "split": split, "instructions": instructions} for i in ids],
                           extras=_drone_extras, progress=progress,
                           desc=f"eval {result.policy} {suite}/{split}")
    result.episodes = sorted(records, key=lambda r: r["episode_id"])
    return result


def _episode_ids(suite: str, split: str, episodes) -> list[int]:
    total = num_episodes(suite, split)
    if episodes is None:
        if total is None:
            raise ValueError("the train split is open-ended: pass episodes as a count or a list of ids")
        return list(range(total))
    if isinstance(episodes, (int, np.integer)):
        if episodes < 1:
            raise ValueError(f"episodes={episodes} must be >= 1")
        if total is None:
            return list(range(int(episodes)))
        return balanced_order(suite, split)[: int(episodes)]
    ids = [int(e) for e in episodes]
    if not ids:
        raise ValueError("episodes is an empty list")
    return ids


def balanced_order(suite: str, split: str) -> list[int]:
    """All ids of a fixed split, round-robin over its classes, so any prefix covers every class."""
    by_class: dict[str, list[int]] = {}
    for i in range(num_episodes(suite, split)):
        by_class.setdefault(episode_category(suite, split, i), []).append(i)
    order = []
    for rank in range(max(len(v) for v in by_class.values())):
        order += [ids[rank] for ids in by_class.values() if rank < len(ids)]
    return order


def _drone_extras(info: dict) -> dict:
    """What a drone episode's record adds to :func:`~sb3_worldvln.episodes.run_episodes`' (ids, class,
    instruction, return, length): its metrics, and the final and reference end poses ``(x, y, z, yaw)``
    in the start frame (metres, radians)."""
    return {**info["metrics"], "final_pose": info["trajectory"][-1].tolist(),
            "reference_end_pose": info["reference"][-1].tolist()}


# ------------------------------------------------------------------------------------------ tables


def format_table(summaries: Sequence[dict], metric: str = "sr") -> str:
    """Markdown table, one row per summary (a policy / instruction style), one column per class, then the
    average over episodes — the layout of the paper's Table 1 (UAV-Flow) and IndoorUAV table."""
    if not summaries:
        raise ValueError("format_table needs at least one summary")
    suite = summaries[0]["suite"]
    groups = UAVFLOW_CLASSES if suite == "uavflow" else INDOOR_DIFFICULTIES
    head = ["Policy", "Instr."] + [CLASS_TITLES[g] for g in groups] + ["Avg"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summaries:
        cells = [s["policy"], s["instructions"] if len(s["instructions"]) < 12 else "file"]
        for g in groups:
            cells.append(_fmt(s["classes"][g][metric]) if g in s["classes"] else "-")
        cells.append(_fmt(s[metric]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_overview(summaries: Sequence[dict]) -> str:
    """Markdown table of the overall SR, SR@1m, NE and nDTW of each summary."""
    lines = ["| Policy | Suite | Split | Instr. | Episodes | SR % | SR@1m % | NE (m) | nDTW |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        lines.append(f"| {s['policy']} | {s['suite']} | {s['split']} | {s['instructions']} | {s['episodes']} | "
                     f"{_fmt(s['sr'])} | {_fmt(s['sr_1m'])} | {s['ne']:.2f} | {s['ndtw']:.3f} |")
    return "\n".join(lines)


def _fmt(value: float) -> str:
    return f"{value:.1f}"
