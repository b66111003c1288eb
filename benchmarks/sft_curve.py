"""Stage-1 learning curve: success rate after fixed wall-clock training budgets, per UAV-Flow class.

Each run trains from scratch in its own process (clean peak memory) on the same demonstrations, then
evaluates on the validation split. Results are appended to the JSON file after every run.

    python benchmarks/sft_curve.py --demos DEMO_DIR --out RUN_DIR --json sft_curve.json \
        --runs tiny:5 tiny:5:gt tiny:5:teacher small:10

A run is ``preset:minutes[:variant]``; variants: ``default`` (:class:`SFTConfig` defaults),
``noteacher`` (the same without the teacher and alignment phases), ``gt`` (decoder on ground-truth
latents only: the paper's L_act), ``predicted`` (decoder on the world model's predicted
latents, L_act also training the world model), ``both`` (the two action losses averaged), ``nograd``
(no teacher, predicted latents without L_act gradient into the world model), ``teacher`` (= default),
``lr2e-3``, ``noworldstate`` (the decoder reads only latents, not the world model's state), ``direct``
(the direct-mapping variant).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

VARIANTS = {
    "default": {},
    "noteacher": {"teacher": False},
    "gt": {"decoder_latents": "gt"},
    "both": {"decoder_latents": "both"},
    "predicted": {"decoder_latents": "predicted"},
    "nograd": {"predicted_grad": False, "teacher": False},
    "teacher": {"teacher": True},
    "lr2e-3": {"lr": 2e-3},
    "noworldstate": {"model_overrides": {"decoder_world_state": False}},
    "direct": {"model_overrides": {"direct_mapping": True}},
}
CLASSES = ("approach", "retreat", "pass", "land", "turn", "move", "shift", "rotate", "surround", "ascend_descend")


def parse_run(spec: str) -> tuple[str, float, str]:
    parts = spec.split(":")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] not in VARIANTS):
        raise ValueError(f"run {spec!r} must be preset:minutes[:variant], variant one of {sorted(VARIANTS)}")
    return parts[0], float(parts[1]), parts[2] if len(parts) == 3 else "default"


def single(args) -> None:
    """One run in this process; prints its record as the last line (JSON)."""
    import torch

    from sb3_worldvln.sft import DemoData, SFTConfig, Trainer

    torch.set_num_threads(args.threads)
    preset, minutes, variant = parse_run(args.single)
    config = SFTConfig(preset=preset, minutes=minutes, batch_size=args.batch_size,
                       final_eval_episodes=args.eval_episodes, seed=args.seed, **VARIANTS[variant])
    run_dir = os.path.join(args.out, f"{preset}_{minutes:g}min_{variant}")
    trainer = Trainer(DemoData(args.demos), run_dir, config, progress=False)
    trainer.run()
    report = trainer.report
    final = report["history"][-1] if report["history"] else {}
    record = {"preset": preset, "minutes": minutes, "variant": variant, "batch_size": args.batch_size,
              "threads": args.threads, "val_episodes": args.eval_episodes, "sr": final.get("sr"),
              "ne": final.get("ne"), "classes": final.get("classes", {}), "phases": report["phases"],
              "main_samples_per_s": report["main_samples_per_s"], "peak_rss_mb": report["peak_rss_mb"],
              "final_losses": report["final_losses"],
              "demonstrations": report["demonstrations"], "model": os.path.join(run_dir, "model.zip")}
    print(json.dumps(record))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", required=True, help="demonstration folder (collected if missing)")
    parser.add_argument("--episodes", type=int, default=2000, help="demonstration episodes to collect if missing")
    parser.add_argument("--out", required=True, help="folder of the runs")
    parser.add_argument("--json", default="sft_curve.json")
    parser.add_argument("--runs", nargs="+", default=["tiny:5", "small:10"])
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--eval-episodes", type=int, default=139, help="validation episodes (139 = the whole split)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--single", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.single:
        single(args)
        return
    for spec in args.runs:
        parse_run(spec)
    from sb3_worldvln.sft import collect_demonstrations

    if not os.path.exists(os.path.join(args.demos, "manifest.json")):
        collect_demonstrations("uavflow", args.demos, args.episodes, n_envs=32)
    records = []
    if os.path.exists(args.json):
        with open(args.json) as f:
            records = json.load(f)
    for spec in args.runs:
        cmd = [sys.executable, __file__, "--demos", args.demos, "--out", args.out, "--single", spec,
               "--batch-size", str(args.batch_size), "--eval-episodes", str(args.eval_episodes),
               "--threads", str(args.threads), "--seed", str(args.seed)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        records.append(json.loads(out.strip().splitlines()[-1]))
        with open(args.json, "w") as f:
            json.dump(records, f, indent=1)
        print_table(records)


def print_table(records: list[dict]) -> None:
    titles = ["Appr", "Retr", "Pass", "Land", "Turn", "Move", "Shift", "Rot", "Surr", "A/D"]
    print("| preset | min | variant | " + " | ".join(titles) + " | SR % | samples/s | peak MB |")
    print("|" + "---|" * (len(titles) + 6))
    for r in records:
        cells = [f"{r['classes'][c]:.0f}" if c in r["classes"] else "-" for c in CLASSES]
        sps = f"{r['main_samples_per_s']:.1f}" if r["main_samples_per_s"] else "-"
        sr = f"{r['sr']:.1f}" if r["sr"] is not None else "-"
        print(f"| {r['preset']} | {r['minutes']:g} | {r['variant']} | " + " | ".join(cells)
              + f" | {sr} | {sps} | {r['peak_rss_mb']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
