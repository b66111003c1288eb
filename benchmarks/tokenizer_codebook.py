"""Codebook use of the video tokenizer: codes in use, perplexity and reconstruction error per scale.

Trains one tokenizer per variant on a demonstration folder, exactly as stage 1's tokenizer phase does
(:meth:`~sb3_worldvln.sft.train.Trainer.tokenizer_step`: same optimiser, learning rate and clips), for a
fixed number of steps, then encodes ``--eval-clips`` clips drawn with another seed and reports, per
quantisation scale, how many codes the clips use, the perplexity of that use (exp of its entropy: the
effective number of codes) and the pixel MSE of the reconstruction from the scales up to it, and the
MSE of the unquantised latent decoded (the floor of the scales)::

    python benchmarks/tokenizer_codebook.py --demos runs/curve/demos --preset small --steps 900 \
        --variant dead_code_threshold=0 --variant dead_code_threshold=0.1 --json codebook.json

A variant is a comma-separated list of model overrides (``name=value``; values are parsed as Python
literals, so ``codebook='per_scale'`` needs the quotes). ``--model`` instead reports the tokenizers of
trained model zips (e.g. stage-1 runs' ``model.zip``) on the same clips, training nothing. The JSON
holds one record per variant or model.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import numpy as np
import torch

from sb3_worldvln.io import atomic_write_text
from sb3_worldvln.model.config import model_override
from sb3_worldvln.sft.data import DemoData
from sb3_worldvln.sft.train import SFTConfig, Trainer


def parse_variant(text: str) -> dict:
    """argparse type of ``--variant``: ``"a=1,b='x'"`` -> ``{"a": 1, "b": "x"}``; an empty string is the
    preset unchanged."""
    return dict(model_override(item) for item in text.split(",") if item)


def add_tokenizer_arguments(parser: argparse.ArgumentParser, example: str) -> None:
    """``--demos``, ``--preset`` and ``--variant`` (``example``: an override for the help text), the
    arguments of the benchmarks that train tokenizer variants."""
    parser.add_argument("--demos", required=True, help="demonstration folder (collect_demonstrations)")
    parser.add_argument("--preset", default="small", choices=["tiny", "small", "base"])
    parser.add_argument("--variant", action="append", default=None, type=parse_variant,
                        help=f"model overrides, e.g. {example} (repeatable; default: the preset)")


def perplexity(ids: np.ndarray, size: int) -> float:
    """exp(entropy) of the empirical distribution of ``ids`` over ``size`` codes."""
    p = np.bincount(ids.ravel(), minlength=size) / ids.size
    p = p[p > 0]
    return float(np.exp(-(p * np.log(p)).sum()))


@torch.no_grad()
def codebook_report(tokenizer, clips: np.ndarray) -> list[dict]:
    """Per scale: codes in use, their perplexity and the pixel MSE of the reconstruction from the
    scales up to it, over ``clips`` (N, T, H, W, 3) uint8 (the tokenizer in eval mode)."""
    tokenizer.eval()
    x = tokenizer.frames_to_float(torch.from_numpy(clips))
    z = tokenizer.encode_continuous(x)
    tokens = tokenizer.quantize(z).tokens
    size = tokenizer.config.codebook_size
    rows = []
    for s, (grid, ids) in enumerate(zip(tokenizer.config.scale_grids, tokens)):
        recon = tokenizer.decode(tokenizer.embed(tokens[: s + 1]))
        rows.append({"scale": s, "grid": list(grid), "codes_used": int(ids.unique().numel()),
                     "perplexity": perplexity(ids.numpy(), size),
                     "pixel_mse": float((recon - x).pow(2).mean())})
    # What the encoder and decoder manage without quantisation: the floor the scales approach.
    rows.append({"scale": "continuous", "grid": list(z.shape[-2:]), "codes_used": None, "perplexity": None,
                 "pixel_mse": float((tokenizer.decode(z) - x).pow(2).mean())})
    return rows


def run_variant(data: DemoData, preset: str, overrides: dict, steps: int, clips: np.ndarray, seed: int) -> dict:
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(data, out, SFTConfig(preset=preset, model_overrides=overrides, seed=seed), progress=False)
        rng = np.random.default_rng(seed)
        trainer.tokenizer.requires_grad_(True)
        t0 = time.perf_counter()
        for _ in range(steps):
            losses = trainer.tokenizer_step(rng.integers(0, len(data), trainer.config.tokenizer_batch_size))
        seconds = time.perf_counter() - t0
        trainer.tokenizer.requires_grad_(False)
        return {"preset": preset, "overrides": overrides, "steps": steps, "train_seconds": seconds,
                "codebook_size": trainer.mconfig.codebook_size, "final_losses": losses,
                "scales": codebook_report(trainer.tokenizer, clips)}


def model_record(path: str, clips: np.ndarray) -> dict:
    """The codebook report of the tokenizer inside the model zip at ``path``."""
    from sb3_worldvln.checkpoints import load_model

    policy = load_model(path).policy
    return {"model": path, "overrides": {}, "codebook_size": policy.config.codebook_size,
            "dead_code_threshold": policy.config.dead_code_threshold,
            "scales": codebook_report(policy.extractor.tokenizer, clips)}


def format_records(records: list[dict]) -> str:
    lines = ["| Variant | Scale | Grid | Codes used | Perplexity | Pixel MSE (scales <= s) |",
             "|---|---|---|---|---|---|"]
    for r in records:
        name = r.get("model") or ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or "preset"
        for s in r["scales"]:
            used = "-" if s["codes_used"] is None else f"{s['codes_used']} / {r['codebook_size']}"
            ppl = "-" if s["perplexity"] is None else f"{s['perplexity']:.1f}"
            lines.append(f"| {name} | {s['scale']} | {s['grid'][0]}x{s['grid'][1]} | {used} | {ppl} | "
                         f"{s['pixel_mse']:.4f} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_tokenizer_arguments(parser, "dead_code_threshold=0")
    parser.add_argument("--model", nargs="+", default=None,
                        help="report the tokenizers of these model zips instead of training variants")
    parser.add_argument("--steps", type=int, default=900, help="tokenizer steps per variant")
    parser.add_argument("--eval-clips", type=int, default=512)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", required=True)
    args = parser.parse_args()
    if args.steps < 1 or args.eval_clips < 1:
        parser.error(f"--steps={args.steps} and --eval-clips={args.eval_clips} must be >= 1")
    if args.model and args.variant:
        parser.error("--model reports trained tokenizers and --variant trains new ones: give one of them")

    data = DemoData(args.demos)
    clips = data.segment_frames(np.random.default_rng(args.seed + 1).integers(0, len(data), args.eval_clips))
    records = []
    for item in args.model or args.variant or [{}]:
        if args.model:
            records.append(model_record(item, clips))
        else:
            records.append(run_variant(data, args.preset, item, args.steps, clips, args.seed))
        atomic_write_text(args.json, json.dumps(records, indent=1) + "\n")
    print(format_records(records))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
