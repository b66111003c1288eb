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


def interface_fields(observation_space: spaces.Space, action_space: spaces.Space) -> dict[str, Any]:
    """The :class:`~sb3_worldvln.envs.config.InterfaceConfig` fields that a model trained on these
    spaces fixes: frames (T, H, W, 3) -> height, width, context_frames = T - 1; instruction (L,) ->
    instruction_len, vocab_size, tokenizer; action (K, 4) -> segment_len. Commands that run a saved
    model build their env from these, so a model trained at 32x32 runs at 32x32 and reads its own ids.

    :raises ValueError: if the spaces are not those of this project's drone envs.
    """
    spaces_ = getattr(observation_space, "spaces", None)
    if not spaces_ or "frames" not in spaces_ or "instruction" not in spaces_:
        raise ValueError(f"the model's observation space is not the simulator's Dict(frames, instruction, state): "
                         f"{observation_space}")
    frames, instruction = spaces_["frames"].shape, spaces_["instruction"]
    if len(frames) != 4 or len(action_space.shape) != 2 or action_space.shape[1] != ACTION_DIM:
        raise ValueError(f"the model's spaces are not the simulator's (frames (T, H, W, 3), action (K, 4)): "
                         f"{observation_space}, {action_space}")
    return dict(height=int(frames[1]), width=int(frames[2]), context_frames=int(frames[0]) - 1,
                instruction_len=int(instruction.shape[0]), vocab_size=int(np.max(instruction.high)) + 1,
                tokenizer=instruction_tokenizer(instruction), segment_len=int(action_space.shape[0]))


def action_space(config) -> spaces.Box:
    """``Box(-1, 1, (K, 4))``: K = ``config.segment_len`` body-frame waypoints (dx, dy, dz, dyaw)."""
    return spaces.Box(-1.0, 1.0, (config.segment_len, ACTION_DIM), np.float32)
