"""Main-phase throughput of stage 1 per model variant: what a richer token layout costs in training speed.

For each variant of model overrides, a stage-1 trainer on the demonstrations caches their tokens and
runs ``--steps`` main-phase steps (its tokenizer untrained and no teacher: the main phase's cost does
not depend on their weights) and reports samples per second, side by side in one process::

    OMP_NUM_THREADS=1 python benchmarks/sft_main_throughput.py --demos runs/shift_demos --steps 60 \\
        --variant "" --variant "spatial_downsample=8" --json throughput.json

(a class subset of a demonstration folder, ``number_reading.py subset``, keeps the token cache short).
"""

from __future__ import annotations

import argparse
import json
import tempfile

from tokenizer_codebook import add_tokenizer_arguments

from sb3_worldvln.io import atomic_write_text
from sb3_worldvln.sft.data import DemoData
from sb3_worldvln.sft.train import SFTConfig, Trainer


def main_throughput(data: DemoData, preset: str, overrides: dict, steps: int) -> dict:
    """Cache the tokens, run ``steps`` main-phase steps; the phases' seconds and main samples/s."""
    config = SFTConfig(preset=preset, model_overrides=overrides, minutes=24 * 60, teacher=False,
                       max_steps=dict(tokenizer=0, main=steps), final_eval_episodes=0)
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(data, out, config, progress=False)
        trainer.run()
    config = trainer.policy.config
    return {"preset": preset, "overrides": overrides, "tokens_per_frame": config.tokens_per_latent_frame,
            "cache_seconds": trainer.report["phases"]["cache"]["seconds"],
            "main_steps": trainer.report["phases"]["main"]["steps"],
            "main_seconds": trainer.report["phases"]["main"]["seconds"],
            "main_samples_per_s": trainer.report["main_samples_per_s"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_tokenizer_arguments(parser, "spatial_downsample=8")
    parser.add_argument("--steps", type=int, default=60, help="main-phase steps per variant")
    parser.add_argument("--json", required=True)
    args = parser.parse_args()
    if args.steps < 1:
        parser.error(f"--steps={args.steps} must be at least 1")
    data = DemoData(args.demos)
    records = []
    for overrides in args.variant or [{}]:
        records.append(main_throughput(data, args.preset, overrides, args.steps))
        atomic_write_text(args.json, json.dumps(records, indent=1) + "\n")
    print("| Variant | Tokens per frame | Main samples/s | Token cache s |\n|---|---|---|---|")
    for r in records:
        name = ", ".join(f"{k}={v!r}" for k, v in r["overrides"].items()) or "preset"
        print(f"| {name} | {r['tokens_per_frame']} | {r['main_samples_per_s']:.1f} | {r['cache_seconds']:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
