"""``sb3-worldvln bench``: throughput benchmarks that print a table and write JSON records.

Each benchmark is a module here with ``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib

BENCHMARKS: dict[str, tuple[str, str]] = {
    "render": ("sb3_worldvln.bench.render", "renderer frames/s against the numpy reference"),
    "env": ("sb3_worldvln.bench.env", "batched vs Dummy vs Subproc VecEnv segments/s"),
    "policy": ("sb3_worldvln.bench.policy", "WorldVLN policy ms per decision segment, segments/s by preset, batch"),
    "grpo": ("sb3_worldvln.bench.grpo", "GRPO vs PPO throughput; advantage-mode x KL ablation"),
    "highway": ("sb3_worldvln.bench.highway", "GRPO + WorldVLN vs PPO on the highway-env tasks, SR per instruction"),
    "mavlink": ("sb3_worldvln.bench.mavlink", "MAVLink reaction times on loopback: reset, link loss, e-stop, fence"),
    "ray": ("sb3_worldvln.bench.ray_rollout", "GRPO rollout segments/s in-process vs RayVecEnv actors (ray extra)"),
    "ddp": ("sb3_worldvln.bench.ddp", "GRPO updates at world sizes 1 and 2, and the all-reduce scaling model"),
    "ddp-sft": ("sb3_worldvln.bench.ddp_sft", "stage-1 main-phase samples/s at world sizes 1 and 2"),
    "gpu": ("sb3_worldvln.bench.gpu", "small/base stage-1 samples/s and GRPO segments/s on a CUDA GPU"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for name, (module_name, help_text) in BENCHMARKS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_bench_module=module_name)
        p.add_argument("--json", metavar="FILE", help="write the results as JSON to FILE")
        importlib.import_module(module_name).add_arguments(p)


def run(args: argparse.Namespace) -> int:
    return int(importlib.import_module(args._bench_module).run(args) or 0)
