"""Does a frame-stem policy use what its stem sees? UAVFlow test SR with the stem's frames as they
are and with them replaced by mid-grey.

A model built with ``frame_stem_downsample`` reads each observed clip's newest raw frame twice: as
tokens of the frozen tokenizer and through its trainable frame stem. Blinding the stem alone (every
frame it gets is mid-grey; the tokens still see the real frames) shows what the stem adds per class:
where SR does not move, the policy decides without it::

    python benchmarks/frame_stem_ablation.py --models runs/stem/model.zip runs/stem/model_60min.zip \\
        --json ablation.json --markdown ablation.md
"""

from __future__ import annotations

import argparse

import torch
from number_reading import model_label, write_report

from sb3_worldvln.checkpoints import load_model, model_env_config
from sb3_worldvln.evaluation import SB3Policy, evaluate

GREY = 128.0


def blind_stem(model) -> None:
    """Make ``model``'s frame stem see mid-grey frames (in place); its tokens are untouched.

    :raises ValueError: for a model without a frame stem.
    """
    stem = model.policy.world_model.frame_stem
    if stem is None:
        raise ValueError("the model has no frame stem (frame_stem_downsample=0); nothing to blind")
    see = stem.forward
    stem.forward = lambda frames: see(torch.full_like(frames, GREY))


def ablation_records(model_path: str, episodes: int | None = None) -> list[dict]:
    """Two records for one model zip, the stem seeing and blind: SR, NE and per-class SR (percent) on
    the first ``episodes`` test episodes (class-balanced; all by default), Fixed instructions,
    deterministic actions."""
    model = load_model(model_path)
    if model.policy.world_model.frame_stem is None:
        raise ValueError(f"{model_path}: the model has no frame stem (frame_stem_downsample=0)")
    records = []
    for stem_input in ("frames", "grey"):
        if stem_input == "grey":  # the same weights, now seeing grey
            blind_stem(model)
        summary = evaluate(SB3Policy(model), "uavflow", "test", "fixed", episodes=episodes, progress=False,
                           **model_env_config(model)).summary()
        records.append({"model": model_path, "stem_input": stem_input, "episodes": summary["episodes"],
                        "sr": summary["sr"], "ne": summary["ne"],
                        "classes": {name: c["sr"] for name, c in summary["classes"].items()}})
    return records


def format_markdown(records: list[dict]) -> str:
    classes = sorted({name for r in records for name in r["classes"]})
    lines = ["| Model | Stem input | " + " | ".join(c.replace("_", " ") for c in classes) + " | Avg | NE m |",
             "|---|---|" + "---|" * (len(classes) + 2)]
    for r in records:
        cells = " | ".join(f"{r['classes'][c]:.1f}" if c in r["classes"] else "-" for c in classes)
        lines.append(f"| {model_label(r['model'])} | {r['stem_input']} | {cells} | {r['sr']:.1f} | {r['ne']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", required=True, help="model zips built with a frame stem")
    parser.add_argument("--episodes", type=int, default=None, help="test episodes (default: all 273)")
    parser.add_argument("--json", default=None)
    parser.add_argument("--markdown", default=None)
    args = parser.parse_args(argv)
    records = [r for path in args.models for r in ablation_records(path, args.episodes)]
    write_report(records, format_markdown(records), args.json, args.markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
