"""``sb3-worldvln average``: the policy weights of snapshots of one run averaged into one zip
(:func:`sb3_worldvln.average.average_models`)."""

from __future__ import annotations

import argparse
import os

from sb3_worldvln.average import average_models
from sb3_worldvln.io import atomic_save_model


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("models", nargs="+", metavar="ZIP",
                        help="snapshots of one run (e.g. runs/x/model_90min.zip runs/x/model.zip); the "
                             "last one gives the saved model everything but the policy weights")
    parser.add_argument("--out", required=True, help="zip to write (written atomically)")
    parser.add_argument("--device", default="cpu")


def run(args: argparse.Namespace) -> int:
    atomic_save_model(average_models(args.models, device=args.device), args.out)
    print(f"[average] {len(args.models)} snapshots -> {os.path.abspath(args.out)}")
    return 0
