"""``sb3-worldvln bench policy``: WorldVLN policy latency and throughput per decision segment.

A decision segment is one call of the policy on a batch of observations: tokenize the T_ctx frames,
encode the instruction, build the world model's cached context, predict the next clip scale by scale
and decode the (K, A) action. Observations are random, with the simulator's default spaces (64x64,
T_ctx = 9, K = 8, A = 4, L = 48), so no env is needed.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from gymnasium import spaces

from sb3_worldvln.bench.common import best_rate, print_table, write_json
from sb3_worldvln.model.config import PRESETS
from sb3_worldvln.policy import WorldVLNPolicy
from sb3_worldvln.sft_cli import model_override


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--presets", nargs="+", default=["tiny", "small"], choices=list(PRESETS))
    parser.add_argument("--model", action="append", default=[], metavar="NAME=VALUE", type=model_override,
                        help="model config override for every preset, e.g. frame_stem_downsample=16 (repeatable)")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64], help="observations per call")
    parser.add_argument("--resolution", type=int, nargs=2, default=[64, 64], metavar=("H", "W"))
    parser.add_argument("--segment-len", type=int, default=8, help="K, waypoints per segment")
    parser.add_argument("--context-frames", type=int, default=8, help="recent frames after the first")
    parser.add_argument("--latent-sampling", action="store_true", help="sample latent tokens (GRPO mode)")
    parser.add_argument("--stochastic", action="store_true", help="sample actions (default: deterministic)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--min-time", type=float, default=1.0, help="seconds per timed repeat")
    parser.add_argument("--device", default="cpu")


def spaces_for(height: int, width: int, segment_len: int, context_frames: int) -> tuple[spaces.Dict, spaces.Box]:
    """The simulator's default observation and action spaces at the given sizes."""
    obs = spaces.Dict(
        frames=spaces.Box(0, 255, (1 + context_frames, height, width, 3), np.uint8),
        instruction=spaces.Box(0, 4095, (48,), np.int64),
        state=spaces.Box(-np.inf, np.inf, (6,), np.float32),
    )
    return obs, spaces.Box(-1, 1, (segment_len, 4), np.float32)


def measure(policy: WorldVLNPolicy, batch: int, deterministic: bool, min_time: float, device: str) -> dict:
    rng = np.random.default_rng(0)
    space = policy.observation_space
    obs = {k: torch.as_tensor(np.stack([space[k].sample() for _ in range(batch)])).float().to(device)
           for k in space.spaces}
    obs["frames"] = torch.as_tensor(rng.integers(0, 256, obs["frames"].shape)).float().to(device)
    obs["instruction"][:, 20:] = 0  # typical instructions use fewer than half the ids

    def call() -> int:
        with torch.no_grad():
            policy.sample_segment(obs, deterministic=deterministic)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        return batch

    rate = best_rate(call, min_time_s=min_time)
    return {"batch": batch, "segments_per_s": rate, "ms_per_segment": 1000.0 / rate,
            "ms_per_call": 1000.0 * batch / rate}


def run(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    obs_space, action_space = spaces_for(*args.resolution, args.segment_len, args.context_frames)
    records = []
    for preset in args.presets:
        torch.manual_seed(0)
        policy = WorldVLNPolicy(obs_space, action_space, lambda _: 1e-4, preset=preset,
                                latent_sampling=args.latent_sampling, **dict(args.model)).to(args.device)
        policy.set_training_mode(False)
        params = sum(p.numel() for p in policy.parameters())
        for batch in args.batches:
            record = {"preset": preset, "params": params, "threads": torch.get_num_threads(),
                      "device": args.device, "latent_sampling": bool(args.latent_sampling),
                      "model_overrides": dict(args.model)}
            record.update(measure(policy, batch, not args.stochastic, args.min_time, args.device))
            records.append(record)
            print_table([record], ["preset", "batch", "ms_per_segment", "ms_per_call", "segments_per_s"])
    print()
    print_table(records, ["preset", "params", "batch", "ms_per_segment", "ms_per_call", "segments_per_s",
                          "threads"])
    write_json(args.json, records)
    return 0
