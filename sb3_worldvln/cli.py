"""The ``sb3-worldvln`` console script.

Each sub-command lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``.
Only the module of the command on the command line is imported (for its arguments, then to run), so
``sb3-worldvln --help`` and ``--version`` import neither torch nor Stable-Baselines3.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Collection, Sequence

from sb3_worldvln import __version__
from sb3_worldvln.errors import UsageError

# command name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("sb3_worldvln.experiments.demo", "the main job: end-to-end demo on the embedded simulator"),
    "bench": ("sb3_worldvln.bench", "benchmarks: render, env, policy, grpo, highway, mavlink, ray, ddp, ddp-sft, gpu"),
    "sft": ("sb3_worldvln.commands.sft", "stage 1: oracle demonstrations, then supervised training to an SB3 zip"),
    "compare": ("sb3_worldvln.experiments.compare",
                "WorldVLN vs direct mapping vs PPO at equal env-step budgets, with a report"),
    "imagine": ("sb3_worldvln.commands.imagine", "imagination probe: predicted latents decoded beside the real frames"),
    "fly": ("sb3_worldvln.commands.fly", "fly a policy on a real or simulated (--dry-run) vehicle over MAVLink"),
    "sim-vehicle": ("sb3_worldvln.envs.mavlink.sim_cli", "run a simulated PX4/ArduPilot MAVLink vehicle"),
    "eval": ("sb3_worldvln.commands.eval", "evaluate a model or baseline on a split: paper tables, JSON, markdown"),
    "average": ("sb3_worldvln.commands.average", "average the policy weights of snapshots of one run into one zip"),
    "train": ("sb3_worldvln.commands.train",
              "GRPO or PPO with the WorldVLN policy; under torchrun, data-parallel on N processes"),
    "zoo": ("sb3_worldvln.commands.zoo", "rl_zoo3 train / enjoy (and -optimize) with GRPO registered"),
}


def build_parser(commands: Collection[str] | None = None) -> argparse.ArgumentParser:
    """The parser of every command; the arguments of ``commands`` only (None: all), whose modules
    are imported for them (the other commands are listed with their help line)."""
    parser = argparse.ArgumentParser(prog="sb3-worldvln", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        if commands is None or name in commands:
            importlib.import_module(module_name).add_arguments(p)
    return parser


def command_of(argv: Sequence[str]) -> str | None:
    """The command named on a command line: its first word that is not an option (the top-level
    options take no value), or None."""
    return next((word for word in argv if not word.startswith("-")), None)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser([command_of(argv)]).parse_args(argv)
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except UsageError as err:
        print(f"sb3-worldvln {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
