"""``sb3-worldvln train``: GRPO or PPO with the WorldVLN policy, on one process or, launched by
torchrun, data-parallel on N (see ``docs/scaling.md``)::

    sb3-worldvln train --env-id worldvln/UAVFlow-v0 --preset tiny --timesteps 20000
    torchrun --nproc_per_node 2 -m sb3_worldvln.cli train --config run.yml

Every field of :class:`~sb3_worldvln.grpo.distributed_train.DistributedTrainConfig` is a flag
(``n_envs`` -> ``--n-envs``); ``--config`` reads a yaml of those fields first and the flags given on the
command line override it.
"""

from __future__ import annotations

import argparse
import dataclasses

import yaml

from sb3_worldvln.errors import UsageError

_MAPPINGS = ("env_kwargs", "algo_kwargs")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sb3_worldvln.grpo.distributed_train import DistributedTrainConfig

    parser.add_argument("--config", help="yaml of the run's fields (the flags below override it)")
    defaults = DistributedTrainConfig()
    for f in dataclasses.fields(DistributedTrainConfig):
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        if f.type == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None,
                                help=f"default: {default}")
        elif f.name in _MAPPINGS:
            parser.add_argument(flag, type=yaml.safe_load, default=None, metavar="YAML",
                                help="a yaml mapping, e.g. '{height: 64}'")
        else:
            kind = {"int": int, "float": float}.get(str(f.type), str)
            parser.add_argument(flag, type=kind, default=None, help=f"default: {default}")


def config_of(args: argparse.Namespace):
    """The run's :class:`DistributedTrainConfig`: ``--config``'s yaml, then the flags that were given.

    :raises UsageError: an unknown yaml key or an invalid value (one line).
    """
    from sb3_worldvln.grpo.distributed_train import DistributedTrainConfig

    names = [f.name for f in dataclasses.fields(DistributedTrainConfig)]
    overrides = {name: getattr(args, name) for name in names if getattr(args, name, None) is not None}
    for name in _MAPPINGS:
        if name in overrides and not isinstance(overrides[name], dict):
            raise UsageError(f"--{name.replace('_', '-')} {overrides[name]!r} is not a yaml mapping")
    try:
        if args.config:
            return DistributedTrainConfig.from_yaml(args.config, **overrides)
        return DistributedTrainConfig(**overrides)
    except (OSError, ValueError, TypeError, yaml.YAMLError) as err:
        raise UsageError(str(err).splitlines()[0]) from None


def run(args: argparse.Namespace) -> int:
    from sb3_worldvln.devices import resolve_device
    from sb3_worldvln.distributed import shutdown
    from sb3_worldvln.grpo.distributed_train import train

    config = config_of(args)
    resolve_device(config.device)  # SB3 would quietly fall back to the CPU from a CUDA it does not find
    try:
        train(config)
    finally:
        shutdown()
    return 0
