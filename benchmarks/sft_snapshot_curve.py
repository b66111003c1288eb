"""Stage-1 learning curve from the snapshots of one run: test SR per class after 10, 30, 60, ... minutes.

Train once with snapshots, then evaluate every snapshot (and the final model) on the test split::

    sb3-worldvln sft --suite uavflow --out runs/curve --episodes 6000 --minutes 120 --preset small \
        --tokenizer-share 0.025 --teacher-share 0.0083 --align-share 0.0042 --snapshot-minutes 10 30 60 \
        --final-eval 0
    python benchmarks/sft_snapshot_curve.py --run runs/curve --json curve.json --markdown curve.md

``--minutes`` picks which snapshots to evaluate (default: every one the run's ``history.json`` lists);
the final ``model.zip`` follows, at the run's total training minutes. ``--deterministic-mode`` sets how
the models pick their deterministic actions (default: each model's own, ``expected``). UAVFlow is evaluated with Fixed
and Open instructions, IndoorUAV with Fixed; the JSON holds one record per snapshot and instruction style.
"""

from __future__ import annotations

import argparse
import json
import os

from sb3_worldvln.checkpoints import load_model, model_env_config
from sb3_worldvln.distributions import DETERMINISTIC_MODES
from sb3_worldvln.evaluation import SB3Policy, evaluate, format_overview, format_table
from sb3_worldvln.io import atomic_write_text
from sb3_worldvln.sft.train import MODEL_ZIP, snapshot_path


def snapshots(run: str, history: dict, minutes: list[float] | None) -> list[tuple[float, str]]:
    """(training minutes, model zip) to evaluate, in order: the run's snapshots (those of ``minutes``
    only, if given), then the final model at the run's total training minutes."""
    taken = [s["minutes"] for s in history.get("snapshots", [])]
    if minutes is not None:
        missing = [m for m in minutes if m not in taken]
        if missing:
            raise ValueError(f"the run took no snapshot at minutes {missing}; it has {taken}")
        taken = minutes
    total = sum(p["seconds"] for p in history["phases"].values()) / 60
    return [*((m, snapshot_path(run, m)) for m in sorted(taken)), (total, os.path.join(run, MODEL_ZIP))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, help="stage-1 run folder (history.json, model_*min.zip)")
    parser.add_argument("--minutes", type=float, nargs="+", default=None, help="snapshots to evaluate")
    parser.add_argument("--instructions", nargs="+", default=None,
                        help="instruction styles (default: fixed open on UAVFlow, fixed on IndoorUAV)")
    parser.add_argument("--episodes", type=int, default=None, help="first N test episodes (default: all)")
    parser.add_argument("--deterministic-mode", default=None, choices=DETERMINISTIC_MODES,
                        help="the models' deterministic action (default: each model's own)")
    parser.add_argument("--n-envs", type=int, default=16)
    parser.add_argument("--json", required=True)
    parser.add_argument("--markdown", default=None)
    args = parser.parse_args()

    with open(os.path.join(args.run, "history.json")) as f:
        history = json.load(f)
    suite = history["env_config"]["suite"]
    styles = args.instructions or (["fixed", "open"] if suite == "uavflow" else ["fixed"])
    steps = {s["minutes"]: s["main_steps"] for s in history.get("snapshots", [])}
    records, summaries = [], []
    for minutes, path in snapshots(args.run, history, args.minutes):
        model = load_model(path, "cpu")
        if args.deterministic_mode is not None:
            model.policy.set_deterministic_mode(args.deterministic_mode)
        env_config = model_env_config(model)
        name = f"{minutes:.3g} min"
        for style in styles:
            print(f"evaluating {name} ({os.path.basename(path)}) on {suite}/test, {style} ...", flush=True)
            result = evaluate(SB3Policy(model, name=name), suite, "test", style, episodes=args.episodes,
                              n_envs=args.n_envs, progress=False, **env_config)
            summary = result.summary()
            summaries.append(summary)
            records.append({"minutes": minutes, "model": os.path.basename(path),
                            "deterministic_mode": model.policy.deterministic_mode,
                            "main_steps": steps.get(minutes, history["phases"]["main"]["steps"]), **summary})
            atomic_write_text(args.json, json.dumps(records, indent=1) + "\n")
    text = "\n\n".join([format_table([s for s in summaries if s["instructions"] == style]) for style in styles]
                       + [format_overview(summaries)])
    text += (f"\n\nPreset `{history['config']['preset']}`, {history['demonstrations']['episodes']} demonstration "
             f"episodes ({history['demonstrations']['samples']} segments), main phase "
             f"{history['main_samples_per_s']:.1f} samples/s, peak RSS {history['peak_rss_mb']:.0f} MB.")
    print("\n" + text)
    if args.markdown:
        atomic_write_text(args.markdown, text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
