"""rl_zoo3 integration: ``sb3-worldvln zoo train|enjoy ...`` runs rl_zoo3's own train / enjoy with GRPO.

rl_zoo3 has no plugin hook for algorithms, so :func:`register` adds GRPO to its tables in this process
(``rl_zoo3.utils.ALGOS["grpo"]``, and a hyperparameter sampler and converter for ``-optimize``), puts a
PPO sampler that keeps the config's preset in place of rl_zoo3's (:func:`sample_ppo_params`) and
makes the project's env ids (aerial VLN and highway tasks) known to gymnasium; then rl_zoo3's
``train()`` / ``enjoy()`` run unchanged with the remaining arguments::

    sb3-worldvln zoo train --algo grpo --env worldvln/UAVFlow-v0 -conf zoo_configs/grpo.yml
    sb3-worldvln zoo train --algo grpo --env worldvln/UAVFlow-v0 -conf zoo_configs/grpo.yml -optimize
    sb3-worldvln zoo enjoy --algo grpo --env worldvln/UAVFlow-v0 -f logs --exp-id 1 --no-render

Logs land in rl_zoo3's layout, ``logs/grpo/worldvln-UAVFlow-v0_1/`` (rl_zoo3 writes an env id's ``/``
as ``-`` in folder names). rl_zoo3 builds its envs with its own ``make_vec_env`` (a ``DummyVecEnv`` of
``gym.make(env_id)``), not the batched simulator; GRPO's exact group resets work on it all the same.

Stage 1 in a GRPO config: the :class:`~sb3_worldvln.grpo.InitFromCheckpoint` callback loads an SFT
or PPO zip into the policy before the first rollout (and makes it GRPO's reference policy, see
``GRPO.set_parameters``)::

    callback:
      - sb3_worldvln.grpo.InitFromCheckpoint:
          path: runs/sft/model.zip
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Sequence
from typing import Any

ACTIONS = ("train", "enjoy")
# Segments per env per PPO rollout that -optimize tries (one segment is K frames of simulation).
N_STEPS_CHOICES = (4, 8, 16, 32, 64)


# -------------------------------------------------------------------------------- registration


def register() -> None:
    """Add GRPO (algorithm, ``-optimize`` sampler and converter) to rl_zoo3 and register the env ids.

    Idempotent. The tables are module-level dicts that rl_zoo3's train, enjoy and experiment manager
    read at call time, so entries added before calling them are seen.
    """
    from rl_zoo3 import hyperparams_opt
    from rl_zoo3.utils import ALGOS

    import sb3_worldvln.envs  # noqa: F401 - registers the aerial VLN ids
    from sb3_worldvln.envs.highway import register_highway_envs
    from sb3_worldvln.grpo import GRPO

    register_highway_envs()
    ALGOS["grpo"] = GRPO
    hyperparams_opt.HYPERPARAMS_SAMPLER["grpo"] = sample_grpo_params
    hyperparams_opt.HYPERPARAMS_CONVERTER["grpo"] = convert_grpo_params
    hyperparams_opt.HYPERPARAMS_SAMPLER["ppo"] = sample_ppo_params


def sample_ppo_params(trial, n_actions: int, n_envs: int, additional_args: dict,
                      n_timesteps: int | None = None) -> dict[str, Any]:
    """Optuna search space for PPO on the project's envs (replaces rl_zoo3's PPO sampler under ``zoo``).

    rl_zoo3's own sampler returns ``policy_kwargs`` (an MLP ``net_arch`` and activation), which replace
    the config's, so a WorldVLN trial lost its preset; and its ``n_steps`` up to 4,096 per env made one
    rollout outrun ``-n`` (a trial of 14 minutes). This one keeps the config's ``policy`` and
    ``policy_kwargs`` and samples ``n_steps`` (segments per env per rollout) from 4 to 64, at most
    ``n_timesteps / n_envs`` where a trial's budget is known, so a trial runs its ``-n`` steps; the rest
    covers the update: learning rate, minibatch size (at most one rollout), epochs, gamma, GAE lambda,
    clip range, entropy weight, gradient clip.

    :param n_timesteps: env steps of a trial (``-n``), None if unknown.
    """
    steps = [n for n in N_STEPS_CHOICES if n_timesteps is None or n * n_envs <= n_timesteps] or [N_STEPS_CHOICES[0]]
    n_steps = trial.suggest_categorical("n_steps", steps)
    batch_size = 2 ** trial.suggest_int("batch_size_pow", 3, 7)
    return {
        "n_steps": n_steps,
        "batch_size": min(batch_size, n_steps * n_envs),
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 1e-3, log=True),
        "n_epochs": trial.suggest_categorical("n_epochs", [1, 2, 4, 8]),
        "gamma": trial.suggest_categorical("gamma", [0.9, 0.95, 0.99]),
        "gae_lambda": trial.suggest_categorical("gae_lambda", [0.8, 0.9, 0.95, 1.0]),
        "clip_range": trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3]),
        "ent_coef": trial.suggest_float("ent_coef", 1e-8, 1e-2, log=True),
        "max_grad_norm": trial.suggest_categorical("max_grad_norm", [0.3, 0.5, 1.0, 5.0]),
    }


def sample_grpo_params(trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Optuna search space for GRPO (rl_zoo3 sampler signature).

    The config keeps ``policy``, ``policy_kwargs``, ``group_size`` (it must divide ``n_envs``) and
    ``n_steps`` (the longest group episode, set by the env's ``max_segments``); the search covers the
    update: learning rate, minibatch size, epochs, clip range, KL weight, advantage mode and decay,
    gradient clip.
    """
    from sb3_worldvln.grpo import ADVANTAGE_MODES

    return convert_grpo_params({
        "learning_rate": trial.suggest_float("learning_rate", 1e-6, 1e-3, log=True),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 3, 8),
        "n_epochs": trial.suggest_categorical("n_epochs", [1, 2, 4, 8]),
        "clip_range": trial.suggest_categorical("clip_range", [0.05, 0.1, 0.2, 0.3]),
        "kl_coef": trial.suggest_categorical("kl_coef", [0.0, 0.01, 0.04, 0.1, 0.9]),
        "advantage_mode": trial.suggest_categorical("advantage_mode", list(ADVANTAGE_MODES)),
        "gamma": trial.suggest_categorical("gamma", [0.8, 0.9, 0.95, 1.0]),
        "max_grad_norm": trial.suggest_categorical("max_grad_norm", [0.3, 0.5, 1.0, 5.0]),
    })


def convert_grpo_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Trial parameters -> GRPO constructor arguments (``batch_size_pow`` p -> ``batch_size`` 2**p)."""
    params = dict(sampled_params)
    if "batch_size_pow" in params:
        params["batch_size"] = 2 ** params.pop("batch_size_pow")
    return params


# ------------------------------------------------------------------------------------ running


def train(argv: Sequence[str]) -> None:
    """rl_zoo3's ``train`` with GRPO registered; ``argv`` as on its command line."""
    from rl_zoo3 import hyperparams_opt
    from rl_zoo3.train import train as zoo_train

    register()
    n_timesteps = trial_timesteps(argv)
    hyperparams_opt.HYPERPARAMS_SAMPLER["ppo"] = functools.partial(sample_ppo_params, n_timesteps=n_timesteps)
    _with_argv("rl_zoo3 train", argv, zoo_train)


def trial_timesteps(argv: Sequence[str]) -> int | None:
    """The ``-n`` / ``--n-timesteps`` of an rl_zoo3 command line (a trial's steps under ``-optimize``),
    or None when it is not given (the config's ``n_timesteps`` then applies)."""
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("-n", "--n-timesteps", type=int, default=-1)
    n_timesteps = parser.parse_known_args(list(argv))[0].n_timesteps
    return n_timesteps if n_timesteps > 0 else None


def enjoy(argv: Sequence[str]) -> None:
    """rl_zoo3's ``enjoy`` with GRPO registered; ``argv`` as on its command line."""
    from rl_zoo3.enjoy import enjoy as zoo_enjoy

    register()
    _with_argv("rl_zoo3 enjoy", argv, zoo_enjoy)


def _with_argv(prog: str, argv: Sequence[str], main) -> None:
    # rl_zoo3's entry points parse sys.argv themselves.
    saved = sys.argv
    sys.argv = [prog, *argv]
    try:
        main()
    finally:
        sys.argv = saved


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=ACTIONS, help="rl_zoo3 entry point to run")
    parser.add_argument("zoo_args", nargs=argparse.REMAINDER,
                        help="rl_zoo3's own arguments (e.g. --algo grpo --env worldvln/UAVFlow-v0 "
                             "-conf zoo_configs/grpo.yml; see `sb3-worldvln zoo train --help`)")


def run(args: argparse.Namespace) -> int:
    {"train": train, "enjoy": enjoy}[args.action](args.zoo_args)
    return 0
