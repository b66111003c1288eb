"""``sb3-worldvln bench policy``: WorldVLN policy latency and throughput per decision segment.

A decision segment is one call of the policy on a batch of observations: tokenize the T_ctx frames,
encode the instruction, build the world model's cached context, predict the next clip scale by scale
and decode the (K, A) action. Observations are random, with the simulator's default spaces (64x64,
T_ctx = 9, K = 8, A = 4, L = 48), so no env is needed.

``ms_text_per_call`` is the instruction encoder's share (the word embedding, hashed-learned,
GloVe with ``--tokenizer glove`` or the frozen MiniLM encoder with ``--tokenizer minilm``, and the text
transformer): it is paid once per distinct instruction
in stage 1's samples and per segment in a rollout.

``--compete N`` also measures each case beside N CPU-bound processes (a busy companion computer) and
records ``ms_per_segment_competing`` next to the idle ``ms_per_segment``; with ``--threads 0 1`` both
torch's default thread pool and one thread are measured in the same run. A pool larger than the free
cores multiplies the decision time under load, which is why ``fly`` runs the policy on one thread.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch
from gymnasium import spaces

from sb3_worldvln.bench.common import best_rate, print_table, write_json
from sb3_worldvln.devices import resolve_device
from sb3_worldvln.envs.config import InterfaceConfig
from sb3_worldvln.envs.spaces import action_space, observation_space
from sb3_worldvln.model.config import PRESETS, model_override
from sb3_worldvln.policy import WorldVLNPolicy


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
    parser.add_argument("--threads", type=int, nargs="+", default=[0],
                        help="torch thread counts to measure, one after the other (0: torch's default)")
    parser.add_argument("--compete", type=int, default=0, metavar="N",
                        help="also measure beside N CPU-bound competing processes (default 0: idle only)")
    parser.add_argument("--min-time", type=float, default=1.0, help="seconds per timed repeat")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default: cpu)")
    parser.add_argument("--tokenizer", default="hashed", choices=("hashed", "glove", "minilm"),
                        help="instruction tokenizer of the spaces: glove gives the policy GloVe vectors, "
                             "minilm the frozen MiniLM encoder (cached per distinct instruction)")


def spaces_for(height: int, width: int, segment_len: int, context_frames: int,
               tokenizer: str = "hashed") -> tuple[spaces.Dict, spaces.Box]:
    """The drone envs' observation and action spaces at the given sizes (``envs.spaces``)."""
    config = InterfaceConfig(height=height, width=width, segment_len=segment_len, context_frames=context_frames,
                             tokenizer=tokenizer)
    return observation_space(config), action_space(config)


def measure(policy: WorldVLNPolicy, batch: int, deterministic: bool, min_time: float, device: str) -> dict:
    rng = np.random.default_rng(0)
    space = policy.observation_space
    obs = {k: torch.as_tensor(np.stack([space[k].sample() for _ in range(batch)])).float().to(device)
           for k in space.spaces}
    obs["frames"] = torch.as_tensor(rng.integers(0, 256, obs["frames"].shape)).float().to(device)
    obs["instruction"][:, 20:] = 0  # typical instructions use fewer than half the ids

    def finished() -> int:
        if device.startswith("cuda"):  # CUDA kernels run asynchronously: time them to their end
            torch.cuda.synchronize()
        return batch

    def call() -> int:
        with torch.no_grad():
            policy.sample_segment(obs, deterministic=deterministic)
        return finished()

    def encode_text() -> int:
        # Uncached: a distinct instruction's cost (a frozen encoder caches the ones it has seen).
        policy.extractor.text_encoder.clear_cache()
        with torch.no_grad():
            policy.extractor.text_encoder(obs["instruction"])
        return finished()

    rate = best_rate(call, min_time_s=min_time)
    text_rate = best_rate(encode_text, min_time_s=min_time)
    return {"batch": batch, "segments_per_s": rate, "ms_per_segment": 1000.0 / rate,
            "ms_per_call": 1000.0 * batch / rate, "ms_text_per_call": 1000.0 * batch / text_rate}


def _burn(stop) -> None:
    """A competing process: pure CPU work until ``stop`` is set."""
    while not stop.is_set():
        sum(i * i for i in range(10_000))


@contextmanager
def competing(n: int) -> Iterator[None]:
    """Run ``n`` CPU-bound processes for the duration of the block (none for n = 0); always stopped."""
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    procs = [ctx.Process(target=_burn, args=(stop,), daemon=True) for _ in range(n)]
    for proc in procs:
        proc.start()
    try:
        yield
    finally:
        stop.set()
        for proc in procs:
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.terminate()


def run(args: argparse.Namespace) -> int:
    if args.compete < 0 or any(t < 0 for t in args.threads):
        raise SystemExit(f"--compete {args.compete} and --threads {args.threads} must be >= 0")
    device = str(resolve_device(args.device))
    default_threads = torch.get_num_threads()
    obs_space, act_space = spaces_for(*args.resolution, args.segment_len, args.context_frames, args.tokenizer)
    records = []
    for preset in args.presets:
        torch.manual_seed(0)
        policy = WorldVLNPolicy(obs_space, act_space, lambda _: 1e-4, preset=preset,
                                latent_sampling=args.latent_sampling, **dict(args.model)).to(device)
        policy.set_training_mode(False)
        params = sum(p.numel() for p in policy.parameters())
        for threads in args.threads:
            torch.set_num_threads(threads or default_threads)
            for batch in args.batches:
                record = {"preset": preset, "params": params, "threads": torch.get_num_threads(),
                          "device": device, "latent_sampling": bool(args.latent_sampling),
                          "tokenizer": obs_space["instruction"].tokenizer,
                          "model_overrides": dict(args.model)}
                record.update(measure(policy, batch, not args.stochastic, args.min_time, device))
                if args.compete:
                    with competing(args.compete):
                        loaded = measure(policy, batch, not args.stochastic, args.min_time, device)
                    record.update(competing_processes=args.compete,
                                  ms_per_segment_competing=loaded["ms_per_segment"])
                records.append(record)
                print_table([record], columns(args))
    torch.set_num_threads(default_threads)
    print()
    print_table(records, ["params", *columns(args)])
    write_json(args.json, records)
    return 0


def columns(args: argparse.Namespace) -> list[str]:
    extra = ["ms_per_segment_competing"] if args.compete else []
    return ["preset", "tokenizer", "threads", "batch", "ms_per_segment", *extra, "ms_per_call", "ms_text_per_call",
            "segments_per_s"]
