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


def _train_args():
    """The options of every :class:`DistributedTrainConfig` field, only those given reaching the config."""
    from sb3_worldvln.config_args import ConfigArgs, Flag
    from sb3_worldvln.grpo.distributed_train import DistributedTrainConfig

    flags = {name: Flag(type=yaml.safe_load, metavar="YAML", help=f"a yaml mapping, e.g. '{example}'")
             for name, example in zip(_MAPPINGS, ("{height: 64}", "{kl_coef: 0.1}"), strict=True)}
    for name in ("tensorboard", "check_sync"):  # --x and --no-x both, so a flag can undo the yaml's value
        flags[name] = Flag(option=f"--{name.replace('_', '-')}", action=argparse.BooleanOptionalAction, convert=bool)
    return ConfigArgs(DistributedTrainConfig, [f.name for f in dataclasses.fields(DistributedTrainConfig)], flags)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="yaml of the run's fields (the flags below override it)")
    _train_args().add_to(parser, only_given=True)


def config_of(args: argparse.Namespace):
    """The run's :class:`DistributedTrainConfig`: ``--config``'s yaml, then the flags that were given.

    :raises UsageError: an unknown yaml key or an invalid value (one line).
    """
    from sb3_worldvln.grpo.distributed_train import DistributedTrainConfig

    overrides = _train_args().values(args)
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
