"""``sb3-worldvln bench ddp-sft``: stage-1 main-phase samples/s at world sizes 1 and 2 (torch.distributed,
gloo, one thread per rank), side by side in one run::

    OMP_NUM_THREADS=1 sb3-worldvln bench ddp-sft --presets tiny,small \\
        --json benchmarks/results/ddp_sft/cpu_2core.json

Oracle demonstrations are collected once (``--episodes`` at ``--height`` x ``--width``). For each preset and
world size, every rank (a spawned process with torchrun's variables on loopback) runs the stage-1
:class:`~sb3_worldvln.sft.train.Trainer` on its part of them: no tokenizer steps (the main phase's cost
does not depend on its weights), no teacher, the token cache, then ``--warmup`` + ``--steps`` main steps of
``--batch-size`` samples per rank. A step's seconds are rank 0's, which every rank runs on (the gradient
all-reduce included); samples/s count every rank's samples of the timed steps. The gradient all-reduce of
the main phase's parameters is then timed alone (``--reps`` times). Every (preset, world size) runs
``--repeats`` times, interleaved, and reports its best and median samples/s (the machine may be shared).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from typing import Any

from sb3_worldvln.bench.common import machine_setup, positive_int, preset_names, print_table, write_json

# The options of this benchmark, recorded as the report's setup (the parent's own entries are not).
SETUP = ("presets", "episodes", "height", "width", "batch_size", "warmup", "steps", "reps", "repeats", "seed")


def _step_seconds_hook():
    """A stage-1 hook that records the (agreed) seconds of every main step in ``.seconds``."""
    from sb3_worldvln.sft.hooks import Hook

    class StepSeconds(Hook):
        def __init__(self) -> None:
            self.seconds: list[float] = []

        def on_step(self, trainer, scalars, seconds) -> None:
            if trainer.state.phase == "main":
                self.seconds.append(seconds)

    return StepSeconds()


def _worker(rank: int, world_size: int, args: argparse.Namespace, preset: str, demos: str) -> dict[str, Any]:
    from sb3_worldvln.distributed import all_reduce_gradients, init_distributed, shutdown
    from sb3_worldvln.sft.data import DemoData
    from sb3_worldvln.sft.train import SFTConfig, Trainer

    ctx = init_distributed("cpu")
    try:
        config = SFTConfig(preset=preset, minutes=24 * 60, teacher=False, batch_size=args.batch_size,
                           max_steps=dict(tokenizer=0, main=args.warmup + args.steps), final_eval_episodes=0,
                           seed=args.seed)
        timer = _step_seconds_hook()
        with tempfile.TemporaryDirectory() as out:
            trainer = Trainer(DemoData(demos, part=(ctx.rank, ctx.world_size)), out, config, progress=False,
                              hooks=[timer], ctx=ctx)
            trainer.run()
        params = trainer.optimizer("main").param_groups[0]["params"]
        start = time.perf_counter()
        for _ in range(args.reps):
            all_reduce_gradients(params, ctx, weight=args.batch_size)
        reduce_ms = 1e3 * (time.perf_counter() - start) / args.reps
        timed = timer.seconds[args.warmup:]
        return {"seconds": timed, "allreduce_ms": reduce_ms if ctx.active else 0.0,
                "parameters": sum(p.numel() for p in params),
                "cache_seconds": trainer.state.phase_stats["cache"].seconds}
    finally:
        shutdown()


def measure(args: argparse.Namespace, preset: str, world_size: int, demos: str) -> dict[str, Any]:
    """One world size: the main phase's step time (rank 0's clock) and samples/s of all ranks."""
    from sb3_worldvln.distributed import spawn_loopback_ranks

    ranks = spawn_loopback_ranks(_worker, world_size, args, preset, demos)
    seconds = ranks[0]["seconds"]
    samples = args.batch_size * world_size
    return {"preset": preset, "world_size": world_size, "step_ms_median": 1e3 * statistics.median(seconds),
            "samples_per_s": samples * len(seconds) / sum(seconds),
            "samples_per_s_per_rank": args.batch_size * len(seconds) / sum(seconds),
            "allreduce_ms": ranks[0]["allreduce_ms"], "allreduce_bytes": 4 * ranks[0]["parameters"],
            "cache_seconds": ranks[0]["cache_seconds"]}


def summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The repeats of one preset and world size: best and median samples/s, median step and all-reduce."""
    rates = [r["samples_per_s"] for r in runs]
    return {"preset": runs[0]["preset"], "world_size": runs[0]["world_size"],
            "step_ms_median": statistics.median(r["step_ms_median"] for r in runs),
            "samples_per_s_best": max(rates), "samples_per_s_median": statistics.median(rates),
            "samples_per_s_per_rank_median": statistics.median(rates) / runs[0]["world_size"],
            "allreduce_ms": statistics.median(r["allreduce_ms"] for r in runs),
            "allreduce_bytes": runs[0]["allreduce_bytes"], "runs": runs}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--presets", default="tiny,small", help="comma-separated presets")
    parser.add_argument("--episodes", type=positive_int, default=16, help="demonstration episodes (all ranks)")
    parser.add_argument("--height", type=positive_int, default=64)
    parser.add_argument("--width", type=positive_int, default=64)
    parser.add_argument("--batch-size", type=positive_int, default=32, help="samples per step per rank")
    parser.add_argument("--warmup", type=positive_int, default=3, help="main steps not timed")
    parser.add_argument("--steps", type=positive_int, default=20, help="timed main steps")
    parser.add_argument("--reps", type=positive_int, default=20, help="timed all-reduces alone")
    parser.add_argument("--repeats", type=positive_int, default=3, help="runs of each preset and world size")
    parser.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    from sb3_worldvln.sft.demos import collect_demonstrations

    presets = preset_names(args.presets)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as demos:
        collect_demonstrations("uavflow", demos, args.episodes, n_envs=8, seed=args.seed, progress=False,
                               height=args.height, width=args.width)
        runs = [measure(args, preset, world_size, demos) for _ in range(args.repeats) for preset in presets
                for world_size in (1, 2)]
    setup = {**{k: getattr(args, k) for k in SETUP}, **machine_setup(load_before)}
    measured = [summary([r for r in runs if (r["preset"], r["world_size"]) == (preset, world_size)])
                for preset in presets for world_size in (1, 2)]
    print_table(measured, ["preset", "world_size", "step_ms_median", "samples_per_s_best", "samples_per_s_median",
                           "samples_per_s_per_rank_median", "allreduce_ms", "allreduce_bytes"])
    write_json(args.json, [{"setup": setup}, *measured])
    return 0
