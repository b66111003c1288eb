"""``sb3-worldvln eval``: a trained model or a baseline on a fixed split, over seeds, as paper tables.

    sb3-worldvln eval --model runs/model.zip --suite uavflow --split test --instructions fixed,open,heldout \\
        --episodes 100 --seeds 0 1 2 --json results.json --markdown results.md

``--model`` is an SB3 zip saved by GRPO or PPO (stage-1 SFT checkpoints are PPO zips), ``pretrained:NAME``
(a model shipped with the package, :mod:`sb3_worldvln.pretrained`), or one of the baselines ``oracle``,
``hover``, ``random``. The env is configured from the model's spaces (frame size, context frames, K,
instruction length, vocabulary), so a model trained at 32x32 is evaluated at 32x32.

Seeds: each seed sets Python's, NumPy's and torch's RNGs (and the random baseline's). Episodes are exact
resets of fixed ids, so a deterministic policy scores the same under every seed; ``--stochastic``
samples the model's actions, and then the seeds measure the policy's spread.

Instructions: one run evaluates every style of ``--instructions`` (default ``fixed,open,heldout``:
the Fixed templates, the train half of the Open phrasings and the held-out half no training run sees,
:mod:`sb3_worldvln.envs.instructions`), and user template files beside them (``fixed,my.yaml``), on
the same episodes. The gap between the ``open`` and ``heldout`` rows is what the policy's language
understanding does not carry over to new wording.

Envs: ``--suite`` (or ``--env`` with a suite's id) runs the drone protocol below. ``--env`` also takes
any other env id registered with gymnasium (the highway tasks ``worldvln/HighwayInstruct-v0`` and
``worldvln/ParkingInstruct-v0``, or a user's env as ``MODULE:ID``, gymnasium's form: importing
``MODULE`` registers ``ID``, see docs/custom_env.md): its episodes are ids
``0 .. --episodes - 1`` of ``--split`` where the env has ``supports_exact_reset`` (else the episodes the
seeded env resets to), and each row reports SR (``info["is_success"]``), the mean return, length and
final ``distance_to_goal`` overall and per ``class_id``. Its instruction styles are reset options (the
package's envs default to ``fixed,open,heldout``; a user's env gets none unless ``--instructions`` names
some), and the package's envs are built from the model's spaces like the drone suites.

JSON: ``rows`` maps each style (a file by its path) to its row: the mean over seeds (``sr``, ``sr_1m``,
``ne``, ``ndtw`` and ``classes``: class -> ``n``, ``sr``, ``sr_1m``, ``ne``, ``ndtw``), ``std`` the
standard deviation over seeds, ``per_seed`` the summaries of each seed. The top level also holds the
first style's row, so a reader of the one-style reports from before (``report["sr"]``) still works.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_worldvln import episodes as loop
from sb3_worldvln import evaluation as ev
from sb3_worldvln.checkpoints import load_model, model_env_config
from sb3_worldvln.distributions import DETERMINISTIC_MODES
from sb3_worldvln.envs import AERIAL_VLN_IDS, HIGHWAY_IDS
from sb3_worldvln.envs.instructions import STYLES, InstructionGrammar
from sb3_worldvln.io import atomic_write_text
from sb3_worldvln.vocabulary import template_texts, warn_unknown_words

SUITES = ("uavflow", "indoor")
SPLITS = ("val", "test")
# Env config fields a user may set for a baseline; for a model they come from its spaces.
ENV_FLAGS = ("height", "width", "context_frames", "segment_len", "max_segments")
DEFAULT_STYLES = ("fixed", "open", "heldout")
# The env ids this package registers; --env takes these and any other id registered with gymnasium.
PACKAGE_IDS = (*AERIAL_VLN_IDS, *HIGHWAY_IDS)
# Fields the package's non-drone envs take from a model's spaces (their config dataclasses' names).
SPACE_FIELDS = ("height", "width", "context_frames", "instruction_len", "vocab_size", "tokenizer", "segment_len")
# Overview columns of a non-drone env's report: summary key -> header.
ENV_COLUMNS = {"sr": "SR %", "return": "Return", "length": "Steps", "distance_to_goal": "Distance (m)",
               "goal_distance": "Distance (m)"}
# Row key of an env run with its own instructions (no style reset option).
ENV_DEFAULT_STYLE = "default"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True,
                        help="path of an SB3 zip (GRPO, PPO or stage-1 SFT), pretrained:NAME (a model shipped "
                             f"with the package, docs/pretrained.md), or a baseline: {', '.join(ev.BASELINES)}")
    parser.add_argument("--suite", default=None, help=f"task suite: {' or '.join(SUITES)} (default: uavflow)")
    parser.add_argument("--env", default=None, metavar="ID",
                        help=f"env id instead of --suite: {', '.join(PACKAGE_IDS)}, or a user's env as "
                             "MODULE:ID, MODULE the module that registers ID with gymnasium")
    parser.add_argument("--split", default="test", help=f"episode split: {' or '.join(SPLITS)} (default: test)")
    parser.add_argument("--instructions", nargs="+", default=None, metavar="STYLE",
                        help="instruction styles, comma- or space-separated, each a row: fixed, open (the train "
                             "phrasings), heldout (phrasings no training run sees), mixed, or a YAML/JSON template "
                             f"file (default: {','.join(DEFAULT_STYLES)}; a user's env: its own)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="first N episodes of the split in class-balanced order (default: all; required "
                             "for an --env other than the suites)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds (default: 0)")
    parser.add_argument("--stochastic", action="store_true", help="sample the model's actions (default: mode)")
    parser.add_argument("--deterministic-mode", default=None, choices=DETERMINISTIC_MODES,
                        help="a WorldVLN model's deterministic action: the expected or the most likely bin "
                             "centre, local (the expected centre over the most likely bin and its neighbours) or "
                             "calibrated (the expected centre without the soft targets' shortfall near +-1) "
                             "(default: the model's own, expected unless it was built otherwise)")
    parser.add_argument("--n-envs", type=int, default=16, help="episodes simulated side by side (default: 16)")
    parser.add_argument("--device", default="cpu",
                        help="torch device of the model: cpu, cuda, cuda:N or auto (default: cpu)")
    parser.add_argument("--json", default=None, metavar="OUT", help="write the results as JSON")
    parser.add_argument("--markdown", default=None, metavar="OUT.md", help="write the tables as markdown")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    for name in ENV_FLAGS:
        parser.add_argument(f"--{name.replace('_', '-')}", type=int, default=None,
                            help="env config of the package's envs for a baseline (a model's spaces fix it)")


def run(args: argparse.Namespace) -> int:
    try:
        _check_args(args)
        from sb3_worldvln.devices import resolve_device  # here: it imports torch, which a baseline never needs

        device = str(resolve_device(args.device))
        model = None if args.model in ev.BASELINES else load_model(args.model, device)
        env_config = _env_config(args, model)
        if args.deterministic_mode is not None:
            _set_deterministic_mode(model, args.deterministic_mode)
        for style in args.instructions:
            if style not in (*STYLES, ENV_DEFAULT_STYLE):  # a user's file: say which of its words the model cannot read
                warn_unknown_words(model, template_texts(style), style)
    except (ValueError, FileNotFoundError) as err:
        print(f"sb3-worldvln eval: error: {err}")
        return 2
    name = args.model if model is None else os.path.splitext(os.path.basename(args.model))[0]
    summary = _suite_summary if args.suite is not None else _env_summary
    try:
        rows = {style: combine([summary(args, model, f"{name} s{seed}", env_config, style, seed)
                                for seed in args.seeds], name, args.seeds)
                for style in args.instructions}
    except ValueError as err:  # the env refused a value (a reset option, the model's spaces): its message names it
        print(f"sb3-worldvln eval: error: --env {args.env}: {err}")
        return 2
    report = {**rows[args.instructions[0]], "rows": rows}
    mode = None if model is None else getattr(model.policy, "deterministic_mode", None)
    report.update(model=args.model, stochastic=bool(args.stochastic), env_config=env_config, deterministic_mode=mode)
    text = format_report(report) if args.suite is not None else format_env_report(report)
    print("\n" + text)
    if args.json:
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
    if args.markdown:
        atomic_write_text(args.markdown, text + "\n")
    return 0


def _check_args(args: argparse.Namespace) -> None:
    """Validate the arguments; resolves ``args.suite`` (None for a non-drone ``--env``) and ``args.instructions``."""
    _resolve_env(args)
    if args.split not in SPLITS:
        raise ValueError(f"--split {args.split!r} is not valid; choose one of {SPLITS}")
    if args.instructions is not None:
        args.instructions = parse_styles(args.instructions)
    elif args.suite is not None or args.env in PACKAGE_IDS:
        args.instructions = list(DEFAULT_STYLES)
    else:
        args.instructions = [ENV_DEFAULT_STYLE]
    if args.suite is None and args.episodes is None:
        raise ValueError(f"--env {args.env} has no fixed split size: pass --episodes N")
    if args.suite is None and args.env not in PACKAGE_IDS:
        given = [f"--{name.replace('_', '-')}" for name in ENV_FLAGS if getattr(args, name) is not None]
        if given:
            raise ValueError(f"{' '.join(given)} configure the package's envs; {args.env} is built with its "
                             "registered kwargs")
    if args.episodes is not None and args.episodes < 1:
        raise ValueError(f"--episodes {args.episodes} must be >= 1")
    if args.n_envs < 1:
        raise ValueError(f"--n-envs {args.n_envs} must be >= 1")
    if not all(0 <= seed < 2**32 for seed in args.seeds):
        raise ValueError(f"--seeds {args.seeds}: every seed must be in [0, 2**32) (NumPy's and torch's range)")
    if len(set(args.seeds)) != len(args.seeds):
        raise ValueError(f"--seeds {args.seeds} repeats a seed")


def _resolve_env(args: argparse.Namespace) -> None:
    """``--suite`` / ``--env`` -> ``args.suite`` (the drone suite, or None for another env) and ``args.env``."""
    import gymnasium as gym

    if args.env is not None and args.suite is not None:
        raise ValueError(f"--env {args.env} and --suite {args.suite} both name the env; give one")
    if args.env is None:
        if (args.suite or "uavflow") not in SUITES:
            raise ValueError(f"--suite {args.suite!r} is not valid; choose one of {SUITES}")
        args.suite = args.suite or "uavflow"
        args.env = next(env_id for env_id, kwargs in AERIAL_VLN_IDS.items() if kwargs["suite"] == args.suite)
        return
    module, _, env_id = args.env.rpartition(":")
    if module:  # gymnasium's "module:id": the module registers the id when imported
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ValueError(f"--env {args.env!r}: cannot import {module!r} ({err})") from None
        args.env = env_id
    if args.env not in gym.registry:
        raise ValueError(f"--env {args.env!r} is not a registered env id; valid: {', '.join(PACKAGE_IDS)}, or "
                         "MODULE:ID where importing MODULE registers ID")
    args.suite = ev.SUITE_ALIASES.get(args.env)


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


def _env_config(args: argparse.Namespace, model) -> dict[str, Any]:
    """The env's constructor kwargs: the ``ENV_FLAGS`` given and, for a model on one of the package's envs,
    the fields its spaces fix (a user's env is built with its registered kwargs: none here)."""
    given = {name: getattr(args, name) for name in ENV_FLAGS if getattr(args, name) is not None}
    if model is None or args.env not in PACKAGE_IDS:
        return given
    if args.suite is not None:
        derived = model_env_config(model)
    else:
        from sb3_worldvln.features import spaces_fields

        fields = spaces_fields(model.observation_space, model.action_space)
        derived = {key: fields[key] for key in SPACE_FIELDS}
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


def _policy(args: argparse.Namespace, model, seed: int, action_space=None) -> ev.Policy:
    """The model (or baseline) to run under ``seed``; ``action_space`` shapes the hover and random
    baselines where the env may report no ``expert_action``."""
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(seed)
    if model is None:
        if args.model == "random":
            return ev.RandomPolicy(seed, action_space)
        return ev.HoverPolicy(action_space) if args.model == "hover" else ev.OraclePolicy()
    return ev.SB3Policy(model, deterministic=not args.stochastic)


# ------------------------------------------------------------------------------------- one run


def _suite_summary(args: argparse.Namespace, model, label: str, env_config: dict[str, Any], style: str,
                   seed: int) -> dict[str, Any]:
    """:meth:`EvalResult.summary` of one style and seed on a drone suite."""
    result = ev.evaluate(_policy(args, model, seed), args.suite, args.split, style, episodes=args.episodes,
                         n_envs=args.n_envs, progress=not args.no_progress, name=label, **env_config)
    return result.summary()


def _env_summary(args: argparse.Namespace, model, label: str, env_config: dict[str, Any], style: str,
                 seed: int) -> dict[str, Any]:
    """The summary of one style and seed on another ``--env`` (:func:`~sb3_worldvln.episodes.summarize`).

    :raises ValueError: if the model's spaces are not the env's, or the env refuses a value.
    """
    from sb3_worldvln.env_util import make_vec_env

    venv = make_vec_env(args.env, min(args.n_envs, args.episodes), seed=seed, vec_env_cls="dummy",
                        env_kwargs=env_config)
    try:
        _check_spaces(model, venv)
        extra = {} if style == ENV_DEFAULT_STYLE else {"instructions": style}
        if loop.supports_exact_reset(venv):
            episodes = [{"episode_id": i, "split": args.split, **extra} for i in range(args.episodes)]
        else:
            episodes = [extra or None] * args.episodes
        records = loop.run_episodes(_policy(args, model, seed, venv.action_space), venv, episodes,
                                    progress=not args.no_progress, desc=f"eval {label} {args.env}")
    finally:
        venv.close()
    return {"env": args.env, "split": args.split, "instructions": style, "policy": label, "episodes": len(records),
            **loop.summarize(records, _group_key(records))}


def _check_spaces(model, venv) -> None:
    if model is None:
        return
    if model.observation_space != venv.observation_space or model.action_space != venv.action_space:
        raise ValueError(f"the model's spaces ({model.observation_space}, {model.action_space}) are not the env's "
                         f"({venv.observation_space}, {venv.action_space})")


def _group_key(records: Sequence[dict]) -> str | None:
    """The per-class key every record has (``class_id``, ``difficulty`` or ``category``), or None."""
    return next((key for key in ("class_id", "difficulty", "category") if all(key in r for r in records)), None)


# ------------------------------------------------------------------------------------ aggregation


def combine(summaries: Sequence[dict], name: str, seeds: Sequence[int]) -> dict[str, Any]:
    """Mean over seeds of :meth:`EvalResult.summary` dicts (same suite, split and episodes), with the
    standard deviation over seeds (``std``, population, 0 for one seed) and the per-seed summaries."""
    first = summaries[0]
    report: dict[str, Any] = {key: first[key] for key in ("suite", "env", "split", "instructions", "episodes")
                              if key in first}
    report["policy"] = name
    report["seeds"] = list(seeds)
    metrics = _float_keys(first)
    for key in metrics:
        report[key] = float(np.mean([s[key] for s in summaries]))
    report["std"] = {key: float(np.std([s[key] for s in summaries])) for key in metrics}
    report["classes"] = {
        group: {"n": stats["n"], **{key: float(np.mean([s["classes"][group][key] for s in summaries]))
                                    for key in _float_keys(stats)}}
        for group, stats in first.get("classes", {}).items()
    }
    report["per_seed"] = [dict(s, seed=seed) for s, seed in zip(summaries, seeds)]
    return report


def _float_keys(summary: dict[str, Any]) -> list[str]:
    """The metric keys of a summary: its float values (counts are ints), in order."""
    return [key for key, value in summary.items() if isinstance(value, float)]


def _table_rows(styles: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of a report's tables: per style, each seed's summary then the mean (the mean alone for one seed)."""
    return [r for style in styles.values() for r in ([*style["per_seed"], style] if len(style["per_seed"]) > 1
                                                     else [style])]


def format_report(report: dict[str, Any]) -> str:
    """The paper-style tables (per instruction style, one row per seed, then the mean) and the overall
    metrics with spread. ``report`` is :func:`run`'s (``rows``: style -> :func:`combine` output) or one
    :func:`combine` output."""
    styles = report.get("rows") or {report["instructions"]: report}
    rows = _table_rows(styles)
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


def format_env_report(report: dict[str, Any]) -> str:
    """The tables of a non-drone ``--env`` run: SR per class and the overall SR, return, length and
    final distance, one row per seed (with several) and per style."""
    styles = report["rows"]
    rows = _table_rows(styles)
    groups = list(next(iter(styles.values()))["classes"])
    lines = [f"## {report['policy']} on {report['env']}/{report['split']}, {', '.join(styles)} instructions, "
             f"{report['episodes']} episodes, seeds {report['seeds']}", ""]
    if groups and "sr" in report:
        lines += ["SR % per class:", "", "| Policy | Instr. | " + " | ".join(groups) + " | Avg |",
                  "|" + "---|" * (len(groups) + 3)]
        for r in rows:
            cells = [f"{r['classes'][g]['sr']:.1f}" if g in r["classes"] else "-" for g in groups]
            lines.append(f"| {r['policy']} | {r['instructions']} | " + " | ".join(cells) + f" | {r['sr']:.1f} |")
        lines.append("")
    metrics = [key for key in ENV_COLUMNS if key in report]
    lines += ["| Policy | Instr. | Episodes | " + " | ".join(ENV_COLUMNS[key] for key in metrics) + " |",
              "|" + "---|" * (len(metrics) + 3)]
    for r in rows:
        lines.append(f"| {r['policy']} | {r['instructions']} | {r['episodes']} | "
                     + " | ".join(f"{r[key]:.2f}" for key in metrics) + " |")
    return "\n".join(lines)
