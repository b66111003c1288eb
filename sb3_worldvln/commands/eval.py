"""``sb3-worldvln eval``: a trained model or a baseline on a fixed split, over seeds, as paper tables.

    sb3-worldvln eval --model runs/model.zip --suite uavflow --split test --instructions fixed,open,heldout \\
        --episodes 100 --seeds 0 1 2 --json results.json --markdown results.md

``--model`` is an SB3 zip saved by GRPO or PPO (stage-1 SFT checkpoints are PPO zips), or one of the
baselines ``oracle``, ``hover``, ``random``. The env is configured from the model's spaces (frame size,
context frames, K, instruction length, vocabulary), so a model trained at 32x32 is evaluated at 32x32.

Seeds: each seed sets Python's, NumPy's and torch's RNGs (and the random baseline's). Episodes are exact
resets of fixed ids, so a deterministic policy scores the same under every seed; ``--stochastic``
samples the model's actions, and then the seeds measure the policy's spread.

Instructions: one run evaluates every style of ``--instructions`` (default ``fixed,open,heldout``:
the Fixed templates, the train half of the Open phrasings and the held-out half no training run sees,
:mod:`sb3_worldvln.envs.instructions`), and user template files beside them (``fixed,my.yaml``), on
the same episodes. The gap between the ``open`` and ``heldout`` rows is what the policy's language
understanding does not carry over to new wording.

JSON: ``rows`` maps each style (a file by its path) to its row: the mean over seeds (``sr``, ``sr_1m``,
``ne``, ``ndtw`` and ``classes``: class -> ``n``, ``sr``, ``sr_1m``, ``ne``, ``ndtw``), ``std`` the
standard deviation over seeds, ``per_seed`` the summaries of each seed. The top level also holds the
first style's row, so a reader of the one-style reports from before (``report["sr"]``) still works.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_worldvln import evaluation as ev
from sb3_worldvln.checkpoints import load_model
from sb3_worldvln.distributions import DETERMINISTIC_MODES
from sb3_worldvln.envs.instructions import STYLES, InstructionGrammar
from sb3_worldvln.envs.spaces import interface_fields
from sb3_worldvln.io import atomic_write_text
from sb3_worldvln.vocabulary import template_texts, warn_unknown_words

SUITES = ("uavflow", "indoor")
SPLITS = ("val", "test")
METRICS = ("sr", "sr_1m", "position_ok", "yaw_ok", "ne", "ndtw", "sdtw")
CLASS_METRICS = ("sr", "sr_1m", "position_ok", "yaw_ok", "ne", "ndtw")
# Env config fields a user may set for a baseline; for a model they come from its spaces.
ENV_FLAGS = ("height", "width", "context_frames", "segment_len", "max_segments")
DEFAULT_STYLES = ("fixed", "open", "heldout")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True,
                        help="path of an SB3 zip (GRPO, PPO or stage-1 SFT), or a baseline: "
                             f"{', '.join(ev.BASELINES)}")
    parser.add_argument("--suite", default="uavflow", help=f"task suite: {' or '.join(SUITES)} (default: uavflow)")
    parser.add_argument("--split", default="test", help=f"episode split: {' or '.join(SPLITS)} (default: test)")
    parser.add_argument("--instructions", nargs="+", default=list(DEFAULT_STYLES), metavar="STYLE",
                        help="instruction styles, comma- or space-separated, each a row: fixed, open (the train "
                             "phrasings), heldout (phrasings no training run sees), mixed, or a YAML/JSON template "
                             f"file (default: {','.join(DEFAULT_STYLES)})")
    parser.add_argument("--episodes", type=int, default=None,
                        help="first N episodes of the split in class-balanced order (default: all)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds (default: 0)")
    parser.add_argument("--stochastic", action="store_true", help="sample the model's actions (default: mode)")
    parser.add_argument("--deterministic-mode", default=None, choices=DETERMINISTIC_MODES,
                        help="a WorldVLN model's deterministic action: the expected or the most likely bin "
                             "centre, local (the expected centre over the most likely bin and its neighbours) or "
                             "calibrated (the expected centre without the soft targets' shortfall near +-1) "
                             "(default: the model's own, expected unless it was built otherwise)")
    parser.add_argument("--n-envs", type=int, default=16, help="episodes simulated side by side (default: 16)")
    parser.add_argument("--device", default="cpu", help="torch device of the model (default: cpu)")
    parser.add_argument("--json", default=None, metavar="OUT", help="write the results as JSON")
    parser.add_argument("--markdown", default=None, metavar="OUT.md", help="write the tables as markdown")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    for name in ENV_FLAGS:
        parser.add_argument(f"--{name.replace('_', '-')}", type=int, default=None,
                            help="env config for a baseline (a model's spaces fix it)")


def run(args: argparse.Namespace) -> int:
    try:
        _check_args(args)
        model = None if args.model in ev.BASELINES else load_model(args.model, args.device)
        env_config = _env_config(args, model)
        if args.deterministic_mode is not None:
            _set_deterministic_mode(model, args.deterministic_mode)
        for style in args.instructions:
            if style not in STYLES:  # a user's file: say which of its words the model cannot read
                warn_unknown_words(model, template_texts(style), style)
    except (ValueError, FileNotFoundError) as err:
        print(f"sb3-worldvln eval: error: {err}")
        return 2
    name = args.model if model is None else os.path.splitext(os.path.basename(args.model))[0]
    rows = {}
    for style in args.instructions:
        results = []
        for seed in args.seeds:
            policy = _policy(args, model, seed)
            result = ev.evaluate(policy, args.suite, args.split, style, episodes=args.episodes, n_envs=args.n_envs,
                                 progress=not args.no_progress, name=f"{name} s{seed}", **env_config)
            results.append(result.summary())
        rows[style] = combine(results, name, args.seeds)
    report = {**rows[args.instructions[0]], "rows": rows}
    mode = None if model is None else getattr(model.policy, "deterministic_mode", None)
    report.update(model=args.model, stochastic=bool(args.stochastic), env_config=env_config, deterministic_mode=mode)
    text = format_report(report)
    print("\n" + text)
    if args.json:
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
    if args.markdown:
        atomic_write_text(args.markdown, text + "\n")
    return 0


def _check_args(args: argparse.Namespace) -> None:
    if args.suite not in SUITES:
        raise ValueError(f"--suite {args.suite!r} is not valid; choose one of {SUITES}")
    if args.split not in SPLITS:
        raise ValueError(f"--split {args.split!r} is not valid; choose one of {SPLITS}")
    args.instructions = parse_styles(args.instructions)
    if args.episodes is not None and args.episodes < 1:
        raise ValueError(f"--episodes {args.episodes} must be >= 1")
    if args.n_envs < 1:
        raise ValueError(f"--n-envs {args.n_envs} must be >= 1")
    if not all(0 <= seed < 2**32 for seed in args.seeds):
        raise ValueError(f"--seeds {args.seeds}: every seed must be in [0, 2**32) (NumPy's and torch's range)")
    if len(set(args.seeds)) != len(args.seeds):
        raise ValueError(f"--seeds {args.seeds} repeats a seed")


def parse_styles(values: Sequence[str]) -> list[str]:
    """``--instructions`` values -> the styles in order: each value is a template file (kept whole) or
    comma-separated style names and files.

    :raises ValueError: (one line) an empty or repeated entry, an unknown style, a missing or malformed file.
    """
    styles = []
    for value in values:
        styles += [value] if os.path.isfile(value) else [part.strip() for part in value.split(",")]
    for style in styles:
        if not style:
            raise ValueError(f"--instructions {','.join(values)!r} has an empty entry; valid: {', '.join(STYLES)} "
                             "or a YAML/JSON template file")
        if style not in STYLES:
            InstructionGrammar(style)  # names the file and what is wrong with it
    if len(set(styles)) != len(styles):
        raise ValueError(f"--instructions {styles} repeats a style")
    return styles


# ------------------------------------------------------------------------------------------ models


def model_env_config(model) -> dict[str, Any]:
    """Env config fields implied by a model's spaces (:func:`~sb3_worldvln.envs.spaces.interface_fields`).

    :raises ValueError: if the model was not trained on the simulator's spaces.
    """
    return interface_fields(model.observation_space, model.action_space)


def _env_config(args: argparse.Namespace, model) -> dict[str, Any]:
    given = {name: getattr(args, name) for name in ENV_FLAGS if getattr(args, name) is not None}
    if model is None:
        return given
    derived = model_env_config(model)
    for key, value in given.items():
        if key in derived and derived[key] != value:
            flag = "--" + key.replace("_", "-")
            raise ValueError(f"{flag} {value} contradicts the model, trained with {key}={derived[key]}")
    return {**given, **derived}


def _set_deterministic_mode(model, mode: str) -> None:
    setter = getattr(getattr(model, "policy", None), "set_deterministic_mode", None)
    if setter is None:
        what = "a baseline" if model is None else type(model.policy).__name__
        raise ValueError(f"--deterministic-mode {mode} needs a WorldVLN model; --model is {what}")
    setter(mode)


def _policy(args: argparse.Namespace, model, seed: int) -> ev.Policy:
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(seed)
    if model is None:
        baseline = ev.BASELINES[args.model]
        return baseline(seed) if baseline is ev.RandomPolicy else baseline()
    return ev.SB3Policy(model, deterministic=not args.stochastic)


# ------------------------------------------------------------------------------------ aggregation


def combine(summaries: Sequence[dict], name: str, seeds: Sequence[int]) -> dict[str, Any]:
    """Mean over seeds of :meth:`EvalResult.summary` dicts (same suite, split and episodes), with the
    standard deviation over seeds (``std``, population, 0 for one seed) and the per-seed summaries."""
    first = summaries[0]
    report: dict[str, Any] = {key: first[key] for key in ("suite", "split", "instructions", "episodes")}
    report["policy"] = name
    report["seeds"] = list(seeds)
    for key in METRICS:
        report[key] = float(np.mean([s[key] for s in summaries]))
    report["std"] = {key: float(np.std([s[key] for s in summaries])) for key in METRICS}
    report["classes"] = {
        group: {"n": stats["n"], **{key: float(np.mean([s["classes"][group][key] for s in summaries]))
                                    for key in CLASS_METRICS}}
        for group, stats in first["classes"].items()
    }
    report["per_seed"] = [dict(s, seed=seed) for s, seed in zip(summaries, seeds)]
    return report


def format_report(report: dict[str, Any]) -> str:
    """The paper-style tables (per instruction style, one row per seed, then the mean) and the overall
    metrics with spread. ``report`` is :func:`run`'s (``rows``: style -> :func:`combine` output) or one
    :func:`combine` output."""
    styles = report.get("rows") or {report["instructions"]: report}
    rows = [r for style in styles.values()
            for r in ([*style["per_seed"], style] if len(style["per_seed"]) > 1 else [style])]
    title = f"{report['policy']} on {report['suite']}/{report['split']}, {', '.join(styles)} instructions"
    lines = [f"## {title}, {report['episodes']} episodes, seeds {report['seeds']}", ""]
    if {"open", "heldout"} & set(styles):
        lines += ["open: the train phrasings; heldout: phrasings no training run sees.", ""]
    lines += ["SR % per class:", "", ev.format_table(rows, "sr"), ""]
    if report["suite"] == "indoor":
        lines += ["NDTW per difficulty:", "", ev.format_table(rows, "ndtw"), ""]
    # Success needs both halves of the rule: these say whether a miss ends in the wrong place or facing wrong.
    lines += ["Within the position rule % (final position error):", "", ev.format_table(rows, "position_ok"), "",
              "Within the yaw rule % (final heading error):", "", ev.format_table(rows, "yaw_ok"), ""]
    lines += [ev.format_overview(rows), ""]
    for style, row in styles.items():
        std = row["std"]
        lines.append(f"{style}: mean +- std over {len(row['seeds'])} seed(s): SR {row['sr']:.1f} +- {std['sr']:.1f} "
                     f"%, SR@1m {row['sr_1m']:.1f} +- {std['sr_1m']:.1f} %, NE {row['ne']:.2f} +- {std['ne']:.2f} m, "
                     f"nDTW {row['ndtw']:.3f} +- {std['ndtw']:.3f}")
    return "\n".join(lines)
