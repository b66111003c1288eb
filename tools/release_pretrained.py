"""Release a trained model as a pretrained policy of the package (:mod:`sb3_worldvln.pretrained`).

    python tools/release_pretrained.py runs/sft/model.zip --name uavflow-small --suite uavflow \\
        --command "sb3-worldvln sft --suite uavflow --out runs/sft --preset small ..."
    python tools/release_pretrained.py --name uavflow-small --suite uavflow --full-test-json full.json

With ``SRC_ZIP`` (a GRPO, PPO or stage-1 zip) it

1. writes a release copy: the same weights and settings, with the optimizer's state emptied (Adam's
   moments are twice the weights and only matter to a run that continues that exact optimizer; SB3's
   ``load`` still finds the optimizer's state dict, now with no state, and GRPO/PPO build their own), without
   the last rollout's observations and without the training machine's tensorboard folder;
2. checks it: at most :data:`~sb3_worldvln.pretrained.MAX_BYTES`, loads back with GRPO's or PPO's
   ``load``, holds the source's exact weights and predicts the source's actions on the suite's
   observations;
3. measures it on the recorded slice, the ``sb3-worldvln eval`` command with the first 60 episodes
   of the test split (deterministic), for the fixed, open and held-out instruction styles;
4. puts the zip in the registry folder and writes its entry in ``models.json`` (both atomically): the
   command that trained it (``--command``), its digest and size, and the scores.

``--full-test-json`` records full-test-split figures from ``sb3-worldvln eval --json`` outputs (whole
test split, deterministic, the suite's), with or without ``SRC_ZIP``: without it the named entry is
updated in place, e.g. after ``sb3-worldvln eval --model pretrained:NAME --json full.json``.
"""

from __future__ import annotations

import argparse
import datetime
import io
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from sb3_worldvln import pretrained
from sb3_worldvln.errors import UsageError
from sb3_worldvln.io import atomic_write_bytes

SUITES = ("uavflow", "indoor")
STYLES = ("fixed", "open", "heldout")
"""The styles measured on the slice: the Fixed templates, the train phrasings, the held-out ones."""
# SB3 attributes of the last rollout, saved in the zip's data: n_envs frames each, of no use to a load.
ROLLOUT_STATE = ("_last_obs", "_last_original_obs", "_last_episode_starts")
# Extras of sb3-worldvln a model of each tokenizer needs to load (the others need none).
EXTRAS = {"minilm-v1": ["minilm"]}
# history.json entries (written by sft beside model.zip) that describe the run, copied into the entry.
HISTORY_KEYS = ("demonstrations", "world_size", "main_samples_per_s")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", nargs="?", metavar="SRC_ZIP", help="the model zip to release (GRPO, PPO or sft)")
    parser.add_argument("--name", required=True, help="registry name, e.g. uavflow-small")
    parser.add_argument("--suite", required=True, choices=SUITES, help="the suite it was trained and is scored on")
    parser.add_argument("--command", default=None, help="the command line that trained it (recorded as trained_with)")
    parser.add_argument("--full-test-json", nargs="+", default=[], metavar="FILE",
                        help="sb3-worldvln eval --json outputs over the whole test split, recorded as the test scores")
    parser.add_argument("--episodes", type=int, default=pretrained.SLICE_EPISODES,
                        help="episodes of the test slice (default: %(default)s, the registry's protocol)")
    parser.add_argument("--n-envs", type=int, default=16, help="episodes simulated side by side (default: 16)")
    parser.add_argument("--registry", default=None, metavar="DIR",
                        help="registry folder (default: the package's, sb3_worldvln/pretrained)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        pretrained.check_name(args.name)
        if args.source is None and not args.full_test_json:
            raise UsageError("give SRC_ZIP to release, or --full-test-json to record figures of a released model")
        test = full_test_scores(args.full_test_json, args.suite) if args.full_test_json else None
        if args.source is None:
            entry = pretrained.info(args.name, args.registry)
            if entry["suite"] != args.suite:
                raise UsageError(f"--suite {args.suite}: {args.name!r} was released for {entry['suite']}")
            entry["scores"]["test"] = test
            pretrained.register(args.name, entry, args.registry)
            print(f"[release] {args.name}: recorded the test split's figures {_srs(test)}")
            return 0
        release(args, test)
    except UsageError as err:
        print(f"release_pretrained: error: {err}", file=sys.stderr)
        return 2
    return 0


def release(args: argparse.Namespace, test: dict[str, Any] | None) -> None:
    """Steps 1-4 of the module docstring for ``args.source``."""
    from sb3_worldvln.checkpoints import load_model

    print(f"[release] loading {args.source}")
    source = load_model(args.source)
    size = os.path.getsize(args.source)
    data = release_bytes(source)
    if len(data) > pretrained.MAX_BYTES:
        raise UsageError(f"the release copy of {args.source} is {len(data):,} bytes; the package ships at most "
                         f"{pretrained.MAX_BYTES:,} per model")
    with tempfile.TemporaryDirectory() as tmp:
        candidate = os.path.join(tmp, f"{args.name}.zip")  # eval's tables name the model after the file
        atomic_write_bytes(candidate, data)
        print(f"[release] release copy: {len(data):,} bytes (source {size:,}); "
              "checking that it loads and predicts as the source")
        check_round_trip(source, candidate, args.suite)
        print(f"[release] measuring it on the first {args.episodes} episodes of the test split: {', '.join(STYLES)}")
        slice_scores = measure_slice(candidate, args.suite, args.episodes, args.n_envs)
    file = f"{args.name}.zip"
    folder = pretrained.FOLDER if args.registry is None else Path(args.registry)
    atomic_write_bytes(folder / file, data)
    entry = describe(source, args, file, data)
    entry["scores"] = {"slice": slice_scores, **({"test": test} if test else {})}
    pretrained.register(args.name, entry, args.registry)
    print(f"[release] {args.name}: {folder / file}, slice SR {_srs(slice_scores)}"
          + (f", test split SR {_srs(test)}" if test else ""))


def release_bytes(model) -> bytes:
    """The zip of ``model`` (a loaded GRPO or PPO) with an empty optimizer state and no rollout state or
    log folder, which it drops from ``model`` itself: its weights stay."""
    model.policy.optimizer.state.clear()  # its param_groups stay: SB3's load reads them back
    for name in ROLLOUT_STATE:
        setattr(model, name, None)
    model.tensorboard_log = None
    buffer = io.BytesIO()
    model.save(buffer)
    return buffer.getvalue()


def check_round_trip(source, candidate: str, suite: str) -> None:
    """:raises UsageError: if ``candidate`` does not load with ``source``'s own algorithm, holds other weights,
    or predicts other deterministic actions on the first observations of seeded ``suite`` episodes."""
    import numpy as np
    import torch

    from sb3_worldvln.checkpoints import model_env_config
    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv

    copy = type(source).load(candidate, device="cpu")
    mine, theirs = source.policy.state_dict(), copy.policy.state_dict()
    if mine.keys() != theirs.keys() or not all(torch.equal(mine[k], theirs[k]) for k in mine):
        raise UsageError("the release copy's weights are not the source's")
    if copy.policy.optimizer.state_dict()["state"]:
        raise UsageError("the release copy still holds an optimizer state")
    venv = AerialVLNVecEnv(4, suite=suite, **model_env_config(source))
    try:
        venv.seed(0)
        obs = venv.reset()
    finally:
        venv.close()
    actions = []
    for model in (source, copy):
        torch.manual_seed(0)
        actions.append(model.predict(obs, deterministic=True)[0])
    if not np.array_equal(*actions):
        raise UsageError("the release copy predicts other actions than the source")


def measure_slice(model: str, suite: str, episodes: int, n_envs: int) -> dict[str, Any]:
    """The scores of ``model`` (a zip) on the slice, through the ``sb3-worldvln eval`` command."""
    from sb3_worldvln.cli import main as cli

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "slice.json")
        argv = pretrained.slice_eval_argv(model, suite, list(STYLES), episodes) + ["--n-envs", str(n_envs),
                                                                                  "--json", out]
        if cli(argv) != 0 or not os.path.exists(out):
            raise UsageError(f"sb3-worldvln {' '.join(argv)} failed")
        report = json.loads(Path(out).read_text())
    return scores_of(report)


def scores_of(report: dict[str, Any]) -> dict[str, Any]:
    """The registry's scores of an ``eval --json`` report: ``split``, ``episodes`` and per built-in style
    its ``sr``, ``sr_1m``, ``ne``, ``ndtw`` and the SR per class (a user file's row is left out: its key
    is a path of this machine)."""
    rows = {style: {**{key: row[key] for key in ("sr", "sr_1m", "ne", "ndtw")},
                    "classes": {group: stats["sr"] for group, stats in row["classes"].items()}}
            for style, row in report["rows"].items() if style in STYLES}
    return {"split": report["split"], "episodes": report["episodes"], "rows": rows}


def full_test_scores(files: list[str], suite: str) -> dict[str, Any]:
    """The test-split scores of ``eval --json`` outputs, their styles merged.

    :raises UsageError: for a file that is not a deterministic run on the whole test split of ``suite``, or
        a style two files hold.
    """
    from sb3_worldvln.envs.tasks import num_episodes

    whole = num_episodes(suite, "test")
    merged: dict[str, Any] = {"split": "test", "episodes": whole, "rows": {}}
    for file in files:
        try:
            report = json.loads(Path(file).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise UsageError(f"--full-test-json {file}: {err}") from None
        got = (report.get("suite"), report.get("split"), report.get("episodes"), bool(report.get("stochastic")))
        if got != (suite, "test", whole, False) or "rows" not in report:
            raise UsageError(f"--full-test-json {file}: (suite, split, episodes, stochastic) is {got}; needed "
                             f"{(suite, 'test', whole, False)}: sb3-worldvln eval --suite {suite} --split test --json")
        rows = scores_of(report)["rows"]
        repeated = sorted(set(rows) & set(merged["rows"]))
        if repeated:
            raise UsageError(f"--full-test-json {file}: styles {repeated} are in another file too")
        merged["rows"].update(rows)
        print(f"[release] {file}: {report.get('model')}, styles {', '.join(rows)}")
    return merged


def describe(model, args: argparse.Namespace, file: str, data: bytes) -> dict[str, Any]:
    """The registry entry of the release copy ``data`` of ``model``, without its scores."""
    import hashlib

    import torch

    from sb3_worldvln.checkpoints import model_env_config

    fields = model_env_config(model)
    if args.command is None:
        print("[release] warning: no --command: the entry records no command line for how it was trained")
    entry = {
        "file": file, "suite": args.suite, "algo": type(model).__name__, "preset": model.policy_kwargs.get("preset"),
        "tokenizer": fields["tokenizer"], "extras": EXTRAS.get(fields["tokenizer"], []),
        "height": fields["height"], "width": fields["width"],
        "trained_with": args.command, "sha256": hashlib.sha256(data).hexdigest(), "size": len(data),
        "released": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d"), "torch": torch.__version__,
    }
    history = Path(args.source).with_name("history.json")
    if history.is_file():  # sft's report of the run: its demonstrations and phases
        report = json.loads(history.read_text())
        entry["training"] = {**{key: report[key] for key in HISTORY_KEYS if key in report},
                             "phases": {name: {"steps": p.get("steps"), "seconds": p.get("seconds")}
                                        for name, p in report.get("phases", {}).items()}}
    return entry


def _srs(scores: dict[str, Any]) -> str:
    return ", ".join(f"{style} {row['sr']:.1f}%" for style, row in scores["rows"].items())


if __name__ == "__main__":
    sys.exit(main())
