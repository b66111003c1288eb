"""Loading trained models whatever algorithm saved them."""

from __future__ import annotations

import os
import zipfile
from typing import Any

from sb3_worldvln import pretrained
from sb3_worldvln.envs.spaces import interface_fields
from sb3_worldvln.errors import UsageError


def load_model(path: str, device: str = "cpu"):
    """Load an SB3 zip saved by GRPO or PPO (a stage-1 SFT checkpoint is a PPO zip), or ``pretrained:NAME``
    (a model shipped with the package, :func:`sb3_worldvln.pretrained.resolve`).

    GRPO zips hold a ``ref_policy`` and are tried with ``GRPO.load`` first; everything else with
    ``PPO.load`` first.

    :raises UsageError: (a ValueError) for a missing file, a file that is not a zip, or a zip neither
        algorithm reads (naming why each could not), in one line: ``path`` is what a user gave.
    """
    from stable_baselines3 import PPO

    from sb3_worldvln.grpo import GRPO

    path = pretrained.resolve(path)
    if not os.path.isfile(path):
        raise UsageError(f"--model {path!r}: no such file (or a baseline: oracle, hover, random)")
    if not zipfile.is_zipfile(path):
        raise UsageError(f"--model {path!r} is not an SB3 zip (saved by model.save)")
    with zipfile.ZipFile(path) as archive:
        names = set(archive.namelist())
    candidates = (GRPO, PPO) if "ref_policy.pth" in names else (PPO, GRPO)
    errors = []
    for algo in candidates:
        try:
            return algo.load(path, device=device)
        except Exception as err:  # noqa: BLE001 - any failure means "not this algorithm"; all are reported
            errors.append(f"{algo.__name__}.load: {type(err).__name__}: {err}")
    raise UsageError(f"--model {path!r} could not be loaded as GRPO or PPO: " + "; ".join(errors))


def model_env_config(model) -> dict[str, Any]:
    """Env config fields implied by a loaded model's spaces (:func:`~sb3_worldvln.envs.spaces.interface_fields`):
    build the drone env from these so that the model sees its own frame size and instruction ids.

    :raises ValueError: if the model was not trained on the simulator's spaces.
    """
    return interface_fields(model.observation_space, model.action_space)
