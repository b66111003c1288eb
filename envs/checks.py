"""The reset and action contracts every env of this project keeps (drone simulator and highway tasks):
one place for the checks, so every env rejects the same mistakes with the same messages."""

from __future__ import annotations

from typing import Any

import numpy as np

RESET_OPTIONS = ("episode_id", "split", "instructions")


def check_reset_options(options: dict[str, Any] | None, splits: tuple[str, ...]) -> dict[str, Any]:
    """A copy of ``reset(options=...)`` with its keys, ``episode_id`` and ``split`` checked.

    :param splits: the env's valid splits.
    :raises ValueError: naming unknown keys (a misspelt key would otherwise be ignored) and the valid
        ones, an ``episode_id`` that is not an int (3.7 is not truncated to 3; bools are refused), or a
        split not in ``splits``.
    """
    opts = dict(options or {})
    unknown = set(opts) - set(RESET_OPTIONS)
    if unknown:
        raise ValueError(f"unknown reset options {sorted(unknown)}; valid: {', '.join(RESET_OPTIONS)}")
    episode_id = opts.get("episode_id")
    if "episode_id" in opts and (isinstance(episode_id, bool) or not isinstance(episode_id, (int, np.integer))):
        raise ValueError(f"episode_id must be an int, got {episode_id!r}")
    if "split" in opts and opts["split"] not in splits:
        raise ValueError(f"split={opts['split']!r} is not valid; choose one of {splits}")
    return opts


def check_action_values(actions: np.ndarray, expected: tuple[int, ...], layout: str) -> np.ndarray:
    """``actions`` as float64 clipped to [-1, 1], after checking its shape, dtype and values.

    :param expected: the shape the env needs.
    :param layout: what the axes are, for the shape error (e.g. ``"K waypoints, dx/dy/dz/dyaw"``).
    :raises ValueError: for another shape, a non-numeric dtype, or NaN / inf values (naming the first).
    """
    actions = np.asarray(actions)
    if actions.shape != tuple(expected):
        raise ValueError(f"actions have shape {actions.shape}; expected {tuple(expected)} ({layout})")
    if not np.issubdtype(actions.dtype, np.number):
        raise ValueError(f"actions must be numeric, got dtype {actions.dtype}")
    bad = ~np.isfinite(actions)
    if bad.any():
        where = np.argwhere(bad)[0].tolist()
        raise ValueError(f"actions contain non-finite values (NaN or inf; first at index {where}); "
                         "nothing was executed")
    return np.clip(actions.astype(np.float64), -1.0, 1.0)
