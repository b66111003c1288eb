"""The observation and action spaces every drone env of this project shares (simulator and MAVLink),
so that a policy trained in simulation loads and runs unchanged on a real vehicle."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_worldvln.envs.text import HASHED, canonical_tokenizer_name, get_tokenizer

STATE_DIM = 6
ACTION_DIM = 4
# Positions relative to the start stay far inside +-1e4 m; finite bounds keep the env checkers quiet.
STATE_BOUND = 1e4


class InstructionIds(spaces.Box):
    """``Box(0, vocab_size - 1, (L,), int64)`` of instruction token ids that also names the tokenizer
    that made them (``tokenizer``, a versioned name from ``sb3_worldvln.envs.text``).

    The name is part of equality, so SB3's space checks (``load(..., env=...)``, ``set_env``) refuse
    an env whose ids mean other words, and it is pickled into every model zip. A plain ``Box`` (a zip
    saved before tokenizers were named) compares as ``hashed-v1``.
    """

    def __init__(self, vocab_size: int, length: int, tokenizer: str = HASHED) -> None:
        super().__init__(0, vocab_size - 1, (length,), np.int64)
        self.tokenizer = canonical_tokenizer_name(tokenizer)

    def __eq__(self, other: Any) -> bool:
        return super().__eq__(other) and instruction_tokenizer(other) == self.tokenizer

    def __repr__(self) -> str:
        return f"InstructionIds({int(self.high.flat[0]) + 1}, {self.shape[0]}, tokenizer={self.tokenizer!r})"


def instruction_tokenizer(space: spaces.Space) -> str:
    """The versioned tokenizer name of an instruction space; ``hashed-v1`` for a plain Box."""
    return getattr(space, "tokenizer", HASHED)


def instruction_space(config) -> InstructionIds:
    """The ``instruction`` space of ``config`` (``instruction_len``, ``vocab_size``, ``tokenizer``)."""
    tokenizer = get_tokenizer(config.tokenizer, config.vocab_size)
    return InstructionIds(tokenizer.vocab_size, config.instruction_len, tokenizer.name)


def observation_space(config) -> spaces.Dict:
    """Dict space of ``config`` (anything with ``context_frames``, ``height``, ``width``,
    ``instruction_len``, ``vocab_size`` and ``tokenizer``; see the env docstring for the meaning of
    each key)."""
    return spaces.Dict({
        "frames": spaces.Box(0, 255, (1 + config.context_frames, config.height, config.width, 3), np.uint8),
        "instruction": instruction_space(config),
        "state": spaces.Box(-STATE_BOUND, STATE_BOUND, (STATE_DIM,), np.float32),
    })


def action_space(config) -> spaces.Box:
    """``Box(-1, 1, (K, 4))``: K = ``config.segment_len`` body-frame waypoints (dx, dy, dz, dyaw)."""
    return spaces.Box(-1.0, 1.0, (config.segment_len, ACTION_DIM), np.float32)
