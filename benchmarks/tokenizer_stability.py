"""Stability of stage 1's tokenizer phase: where (if anywhere) it collapses, and what happens around it.

Replays the tokenizer phase of ``sb3-worldvln sft`` step for step (the same trainer, seed, batches and
optimiser; on one torch thread the replay is exact) for each variant of model overrides, e.g. the
dead-code pool before and after the restart fix::

    OMP_NUM_THREADS=1 python benchmarks/tokenizer_stability.py --demos runs/demos12k/demos --steps 1700 \
        --variant "dead_code_pool='all'" --variant "dead_code_pool='finest'" --json stability.json

A variant is a comma-separated list of model overrides (as in ``tokenizer_codebook.py``). Per variant:
the smoothed reconstruction loss (the trainer's own average over about 50 steps) at its best and at the
end, and the collapse step: the first, after ``--warmup`` steps, at which the smoothed reconstruction
exceeds ``--factor`` times its best so far (none if never; the replay stops ``--after-collapse`` steps
later). The trace holds, every ``--trace-every`` steps and at every step from 25 before a collapse,
the losses and the RMS of the continuous latent; ``restarts`` lists each dead-code restart with the
number of codes it moved and the largest norm a moved code took, beside the codebook's median norm.
``--save-dir`` also writes each variant's model zip as its replay left it, for ``tokenizer_objects.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

from tokenizer_codebook import add_tokenizer_arguments

from sb3_worldvln.io import atomic_write_text
from sb3_worldvln.sft.data import DemoData
from sb3_worldvln.sft.train import SFTConfig, Trainer, smoothed_loss


def find_collapse(reconstruction: list[float], warmup: int, factor: float) -> tuple[int | None, list[float]]:
    """The collapse step (1-based) of a per-step reconstruction series and the smoothed series.

    :return: the first step after ``warmup`` whose smoothed loss exceeds ``factor`` times the lowest
        smoothed loss before it (None if none), and the smoothed losses.
    """
    smoothed: list[float] = []
    best = float("inf")
    for step, value in enumerate(reconstruction, start=1):
        smoothed.append(smoothed_loss(smoothed[-1] if smoothed else None, value))
        if step > warmup and smoothed[-1] > factor * best:
            return step, smoothed
        best = min(best, smoothed[-1])
    return None, smoothed


def run_variant(data: DemoData, preset: str, overrides: dict, args: argparse.Namespace,
                save_path: str | None = None) -> dict:
    """Replay one variant's tokenizer phase; ``save_path``: also write the model zip as the replay left
    it (only its tokenizer trained, like an sft run's ``tokenizer.zip``)."""
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(data, out, SFTConfig(preset=preset, model_overrides=overrides, seed=args.seed),
                          progress=False)
        tokenizer, quantizer = trainer.tokenizer, trainer.tokenizer.quantizer
        latent_rms: list[float] = []
        tokenizer.temporal_merge.register_forward_hook(
            lambda module, inputs, output: latent_rms.append(float(output.detach().pow(2).mean().sqrt())))
        restarts: list[dict] = []
        track_usage = quantizer._track_usage

        def recording_track_usage(tokens, residuals):  # what each restart moved, and where to
            before = quantizer.codebooks.detach().clone()
            track_usage(tokens, residuals)
            after = quantizer.codebooks.detach()
            moved = (after != before).any(-1)
            if moved.any():
                restarts.append({"step": len(trace_losses) + 1, "codes_moved": int(moved.sum()),
                                 "largest_new_norm": float(after[moved].norm(dim=-1).max()),
                                 "median_code_norm": float(before.norm(dim=-1).median())})

        quantizer._track_usage = recording_track_usage
        tokenizer.requires_grad_(True)
        trace_losses: list[dict] = []
        collapse, t0 = None, time.perf_counter()
        for _ in range(args.steps):
            trace_losses.append(trainer.tokenizer_step(trainer._sample(trainer.config.tokenizer_batch_size,
                                                                        labelled=False)))
            collapse, smoothed = find_collapse([r["reconstruction"] for r in trace_losses], args.warmup,
                                               args.factor)
            if collapse is not None and len(trace_losses) >= collapse + args.after_collapse:
                break
        seconds = time.perf_counter() - t0
        if save_path is not None:
            trainer.save_model(save_path)
    best = min(range(len(smoothed)), key=smoothed.__getitem__)
    near_collapse = range(collapse - 25, len(trace_losses) + 1) if collapse else range(0)
    trace = [{"step": step, **losses, "latent_rms": latent_rms[step - 1]}
             for step, losses in enumerate(trace_losses, start=1)
             if step % args.trace_every == 0 or step in near_collapse]
    return {"preset": preset, "overrides": overrides, "steps": len(trace_losses), "seconds": seconds,
            "best_step": best + 1, "best_reconstruction": smoothed[best], "final_reconstruction": smoothed[-1],
            "collapse_step": collapse, "restarts": restarts, "trace": trace}


def format_records(records: list[dict]) -> str:
    lines = ["| Variant | Steps | Collapse step | Best smoothed reconstruction (step) | At the end |",
             "|---|---|---|---|---|"]
    for r in records:
        name = ", ".join(f"{k}={v!r}" for k, v in r["overrides"].items()) or "preset"
        lines.append(f"| {name} | {r['steps']} | {r['collapse_step'] or 'none'} | "
                     f"{r['best_reconstruction']:.4f} ({r['best_step']}) | {r['final_reconstruction']:.4f} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_tokenizer_arguments(parser, "dead_code_pool='all'")
    parser.add_argument("--steps", type=int, default=1700, help="tokenizer steps per variant at most")
    parser.add_argument("--warmup", type=int, default=100, help="steps before a collapse can be called")
    parser.add_argument("--factor", type=float, default=2.0, help="collapse: smoothed loss above this x its best")
    parser.add_argument("--after-collapse", type=int, default=30, help="steps replayed after a collapse")
    parser.add_argument("--trace-every", type=int, default=25)
    parser.add_argument("--seed", type=int, default=0, help="the sft run's --seed")
    parser.add_argument("--json", required=True)
    parser.add_argument("--save-dir", help="write each variant's model zip here as variant_<i>.zip (i from 0), "
                                           "e.g. for tokenizer_objects.py")
    args = parser.parse_args()
    for name in ("steps", "warmup", "after_collapse", "trace_every"):
        if getattr(args, name) < (0 if name in ("warmup", "after_collapse") else 1):
            parser.error(f"--{name.replace('_', '-')}={getattr(args, name)} is out of range")
    if not args.factor > 1:
        parser.error(f"--factor={args.factor} must be > 1")

    data = DemoData(args.demos)
    records = []
    if args.save_dir:
        os.makedirs(args.save_dir, exist_ok=True)
    for index, overrides in enumerate(args.variant or [{}]):
        save_path = os.path.join(args.save_dir, f"variant_{index}.zip") if args.save_dir else None
        records.append({**run_variant(data, args.preset, overrides, args, save_path), "zip": save_path})
        atomic_write_text(args.json, json.dumps(records, indent=1) + "\n")
        print(format_records(records[-1:]), flush=True)
    print(format_records(records))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
