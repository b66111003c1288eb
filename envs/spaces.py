"""The observation and action spaces every drone env of this project shares (simulator and MAVLink),
so that a policy trained in simulation loads and runs unchanged on a real vehicle."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

STATE_DIM = 6
ACTION_DIM = 4
# Positions relative to the start stay far inside +-1e4 m; finite bounds keep the env checkers quiet.
STATE_BOUND = 1e4


def observation_space(config) -> spaces.Dict:
    """Dict space of ``config`` (anything with ``context_frames``, ``height``, ``width``,
    ``instruction_len`` and ``vocab_size``; see the env docstring for the meaning of each key)."""
    return spaces.Dict({
        "frames": spaces.Box(0, 255, (1 + config.context_frames, config.height, config.width, 3), np.uint8),
        "instruction": spaces.Box(0, config.vocab_size - 1, (config.instruction_len,), np.int64),
        "state": spaces.Box(-STATE_BOUND, STATE_BOUND, (STATE_DIM,), np.float32),
    })


def action_space(config) -> spaces.Box:
    """``Box(-1, 1, (K, 4))``: K = ``config.segment_len`` body-frame waypoints (dx, dy, dz, dyaw)."""
    return spaces.Box(-1.0, 1.0, (config.segment_len, ACTION_DIM), np.float32)
