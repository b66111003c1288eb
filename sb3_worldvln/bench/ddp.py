"""``sb3-worldvln bench ddp``: GRPO updates at world sizes 1 and 2 (torch.distributed, gloo, one thread per
rank), side by side in one run, and the all-reduce scaling model of docs/scaling.md from the measured step
times::

    OMP_NUM_THREADS=1 sb3-worldvln bench ddp --presets tiny,small \\
        --json benchmarks/results/ddp_grpo/cpu_2core.json

For each preset and world size, every rank (a spawned process with torchrun's variables on loopback)
builds GRPO with the WorldVLN policy on its own ``--n-envs`` sub-envs, collects one rollout (not timed)
and times ``--updates`` calls of ``train()`` on it (the ``--n-epochs`` optimizer steps of each include
the gradient all-reduce), then ``--reps`` gradient all-reduces alone. The model part counts every
preset's trainable parameters (the bytes each optimizer step all-reduces, float32) and predicts the
ring all-reduce time ``2 (N - 1) / N * bytes / bandwidth`` and the efficiency
``t_step / (t_step + t_allreduce)`` at ``--workers`` on ``--gbit`` links, from the measured world-size-1
step time where one was measured.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

from sb3_worldvln.bench.common import machine_setup, positive_int, preset_names, print_table, write_json
from sb3_worldvln.errors import UsageError

# The options of this benchmark, recorded as the report's setup (the parent's own entries are not).
SETUP = ("presets", "n_envs", "group_size", "n_steps", "n_epochs", "updates", "reps", "height", "width", "workers",
         "gbit", "seed")


def _grpo(args: argparse.Namespace, preset: str, seed: int):
    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.grpo.grpo import GRPO

    env = AerialVLNVecEnv(args.n_envs, height=args.height, width=args.width)
    return GRPO("WorldVLNPolicy", env, n_steps=args.n_steps, batch_size=args.n_envs * args.n_steps,
                n_epochs=args.n_epochs, group_size=args.group_size, seed=seed, device="cpu",
                policy_kwargs={"preset": preset})


def _worker(rank: int, world_size: int, args: argparse.Namespace, preset: str) -> dict[str, Any]:
    from sb3_worldvln.distributed import all_reduce_gradients, init_distributed, shutdown

    ctx = init_distributed("cpu")
    try:
        model = _grpo(args, preset, args.seed)
        steps = [0]
        model.policy.optimizer.register_step_post_hook(lambda *_: steps.__setitem__(0, steps[0] + 1))
        _, callback = model._setup_learn(10**9, None)
        callback.on_training_start(locals(), globals())  # the broadcast of rank 0's weights
        model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
        model.train()  # warm-up
        start, before = time.perf_counter(), steps[0]
        for _ in range(args.updates):
            model.train()
        train_s, n_steps = time.perf_counter() - start, steps[0] - before
        start = time.perf_counter()
        for _ in range(args.reps):
            all_reduce_gradients(model.policy.parameters(), ctx)
        reduce_s = (time.perf_counter() - start) / args.reps
        return {"step_ms": 1e3 * train_s / n_steps, "allreduce_ms": 1e3 * reduce_s if ctx.active else 0.0,
                "segments": int(model.rollout_buffer.valid.sum())}
    finally:
        shutdown()


def measure(args: argparse.Namespace, preset: str, world_size: int) -> dict[str, Any]:
    """One world size: rank 0's optimizer steps per second and the whole run's trained segments per second."""
    from sb3_worldvln.distributed import spawn_loopback_ranks

    ranks = spawn_loopback_ranks(_worker, world_size, args, preset)
    step_ms = max(r["step_ms"] for r in ranks.values())  # the ranks step together; the slowest sets the pace
    segments_per_step = sum(r["segments"] for r in ranks.values()) / args.n_epochs / world_size
    return {"preset": preset, "world_size": world_size, "step_ms": step_ms,
            "optimizer_steps_per_s": 1e3 / step_ms,
            "trained_segments_per_s": 1e3 / step_ms * segments_per_step * world_size,
            "allreduce_ms": ranks[0]["allreduce_ms"]}


def trainable_parameters(args: argparse.Namespace, preset: str) -> int:
    """Parameters with ``requires_grad`` of GRPO's WorldVLN policy of ``preset`` (what is all-reduced)."""
    model = _grpo(argparse.Namespace(**{**vars(args), "n_envs": args.group_size}), preset, 0)
    return sum(p.numel() for p in model.policy.parameters() if p.requires_grad)


def scaling_model(parameters: int, step_ms: float | None, workers: list[int], gbit: float) -> dict[str, Any]:
    """Ring all-reduce seconds per optimizer step and the efficiency at each worker count."""
    nbytes = 4 * parameters
    record: dict[str, Any] = {"trainable_parameters": parameters, "allreduce_bytes": nbytes}
    for n in workers:
        allreduce_ms = 1e3 * 2 * (n - 1) / n * nbytes / (gbit * 1e9 / 8)
        record[f"ring_allreduce_ms_{n}"] = allreduce_ms
        record[f"efficiency_{n}"] = None if step_ms is None else step_ms / (step_ms + allreduce_ms)
        # The single-rank step time at which the all-reduce costs 10 %: a bigger batch or a slower
        # accelerator gets there.
        record[f"step_ms_for_90pct_{n}"] = 9 * allreduce_ms
    return record


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--presets", default="tiny,small", help="presets to time (all are counted)")
    parser.add_argument("--n-envs", type=positive_int, default=8, help="sub-envs per rank")
    parser.add_argument("--group-size", type=positive_int, default=4)
    parser.add_argument("--n-steps", type=positive_int, default=4, help="segments per sub-env per rollout")
    parser.add_argument("--n-epochs", type=positive_int, default=4, help="optimizer steps per update")
    parser.add_argument("--updates", type=positive_int, default=3, help="timed train() calls per rank")
    parser.add_argument("--reps", type=positive_int, default=20, help="timed all-reduces alone")
    parser.add_argument("--height", type=positive_int, default=64)
    parser.add_argument("--width", type=positive_int, default=64)
    parser.add_argument("--workers", default="8,64", help="worker counts of the scaling model")
    parser.add_argument("--gbit", type=float, default=10.0, help="link bandwidth of the model, Gbit/s")
    parser.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    from sb3_worldvln.model.config import PRESETS

    timed = preset_names(args.presets)
    if not all(n.strip().isdigit() and int(n) >= 1 for n in args.workers.split(",")):
        raise UsageError(f"--workers {args.workers!r} is not comma-separated integers >= 1 (e.g. 8,64)")
    workers = [int(n) for n in args.workers.split(",")]

    load_before = os.getloadavg()
    measured = [measure(args, preset, world_size) for preset in timed for world_size in (1, 2)]
    setup = {**{k: getattr(args, k) for k in SETUP}, **machine_setup(load_before)}
    print_table(measured, ["preset", "world_size", "step_ms", "optimizer_steps_per_s", "trained_segments_per_s",
                           "allreduce_ms"])
    single = {r["preset"]: r["step_ms"] for r in measured if r["world_size"] == 1}
    model = [{"preset": preset, **scaling_model(trainable_parameters(args, preset), single.get(preset), workers,
                                                 args.gbit)} for preset in PRESETS]
    print_table(model, ["preset", "trainable_parameters", "allreduce_bytes",
                        *(f"{k}_{n}" for n in workers for k in ("ring_allreduce_ms", "efficiency"))])
    write_json(args.json, [{"setup": setup}, *measured, *model])
    return 0
