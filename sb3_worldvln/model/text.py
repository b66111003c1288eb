"""Instruction encoder: embeddings of hashed sub-word ids and a small transformer."""

from __future__ import annotations

import math
import os

import torch
from torch import nn

from sb3_worldvln.model.config import WorldVLNConfig
from sb3_worldvln.model.layers import Block, sincos_1d

NUMBER_PERIODS = (10.0, 30.0, 90.0, 360.0)
"""Periods of the sine-cosine features of a number's value (:func:`number_features`)."""
NUMBER_FEATURES = 2 + 2 * len(NUMBER_PERIODS)


def number_values(ids: torch.Tensor, first_digit_id: int, decimal_point_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The value of the number each token belongs to, for instructions spelled digit by digit.

    A number is a maximal run of digit and decimal-point ids (``"12.5"`` -> ``1 2 . 5``); digits after
    the run's first point are its fractional part.

    :param ids: (B, L) int64 instruction ids.
    :return: (B, L) float32 values (0 outside numbers) and (B, L) bool, True on the tokens of a number.
    """
    digit = ids - first_digit_id
    is_digit = (digit >= 0) & (digit <= 9)
    is_point = ids == decimal_point_id
    in_number = is_digit | is_point
    batch, length = ids.shape
    starts = in_number & ~nn.functional.pad(in_number[:, :-1], (1, 0), value=False)
    run = torch.cumsum(starts.long(), 1) * in_number  # (B, L): 1, 2, ... per number, 0 outside
    position = torch.arange(length, device=ids.device).expand(batch, length)
    first_point = torch.full((batch, length + 1), length, dtype=torch.long, device=ids.device).scatter_reduce(
        1, run, torch.where(is_point, position, length), "amin")
    integer = is_digit & (position < first_point.gather(1, run))
    # With k the ordinal of a digit inside its number (1, 2, ...), the number's value is
    # 10**k_last * sum(d * 10**-k), k_last being the ordinal of its last integer digit: one formula for
    # the integer and the fractional part.
    ordinal = torch.cumsum(is_digit.long(), 1).double()
    zeros = torch.zeros(batch, length + 1, dtype=torch.float64, device=ids.device)
    before = (zeros + length + 1).scatter_reduce(1, run, torch.where(is_digit, ordinal, length + 1.0), "amin") - 1
    ordinal = ordinal - before.gather(1, run)
    last_integer = zeros.scatter_reduce(1, run, torch.where(integer, ordinal, 0.0), "amax")
    scaled = zeros.scatter_add(1, run, torch.where(is_digit, digit.double() * 10.0 ** -ordinal, 0.0))
    values = (scaled * 10.0 ** last_integer).gather(1, run) * in_number
    return values.float(), in_number


def number_features(values: torch.Tensor) -> torch.Tensor:
    """(..., ) values -> (..., NUMBER_FEATURES): value / 100, log(1 + value) and sine-cosine pairs of
    the periods :data:`NUMBER_PERIODS` (degrees and metres of the built-in grammars span 1 to 360)."""
    angles = values[..., None] * (2 * math.pi / torch.tensor(NUMBER_PERIODS, device=values.device))
    return torch.cat([values[..., None] / 100.0, torch.log1p(values.clamp(min=0))[..., None],
                      torch.sin(angles), torch.cos(angles)], dim=-1)


class TextEncoder(nn.Module):
    """Encodes instruction ids (B, L) int64 (0 = padding) into (B, L, text_width) and a validity mask.

    Padding positions are masked out of attention and their outputs are zero. Ids are hashed words
    and single digits (see ``sb3_worldvln.envs.text``), so the embedding table has exactly
    ``vocab_size`` rows and nothing depends on a fitted vocabulary. With ``config.number_embedding``
    every token of a number also gets an MLP embedding of the number's value, zero at initialisation:
    from digit embeddings alone the model has to learn place value, and did not in stage 1's budget.
    """

    def __init__(self, config: WorldVLNConfig) -> None:
        super().__init__()
        self.config = config
        self.embedding = nn.Embedding(config.vocab_size, config.text_width, padding_idx=0)
        position = sincos_1d(config.instruction_len, config.text_width)
        self.register_buffer("position", position, persistent=False)
        self.blocks = nn.ModuleList(
            Block(config.text_width, config.text_heads, config.dropout) for _ in range(config.text_layers)
        )
        self.norm = nn.LayerNorm(config.text_width)
        self.number = None
        if config.number_embedding:
            self.number = nn.Sequential(nn.Linear(NUMBER_FEATURES, config.text_width), nn.GELU(),
                                        nn.Linear(config.text_width, config.text_width))
            nn.init.zeros_(self.number[-1].weight)
            nn.init.zeros_(self.number[-1].bias)

    def forward(self, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:param ids: (B, L) integer ids (float ids from an SB3 buffer are rounded), 0 = padding.
        :return: (B, L, text_width) float and (B, L) bool mask, True for real tokens.
        """
        if ids.dim() != 2 or ids.shape[1] > self.config.instruction_len:
            raise ValueError(
                f"instruction ids must be (B, L), L <= {self.config.instruction_len}; got {tuple(ids.shape)}"
            )
        ids = ids.round().long() if ids.is_floating_point() else ids.long()
        if ids.numel() and (ids.min() < 0 or ids.max() >= self.config.vocab_size):
            raise ValueError(
                f"instruction ids must be in [0, {self.config.vocab_size}), got {ids.min().item()} to "
                f"{ids.max().item()}; is vocab_size the env's?"
            )
        valid = ids != 0
        x = self.embedding(ids) + self.position[: ids.shape[1]]
        if self.number is not None:
            values, in_number = number_values(ids, self.config.first_digit_id, self.config.decimal_point_id)
            x = x + self.number(number_features(values)) * in_number[..., None]
        # An all-padding instruction still attends to itself, so no row of the mask is empty.
        keys = valid | ~valid.any(1, keepdim=True)
        mask = keys[:, None, :].expand(-1, ids.shape[1], -1)
        for block in self.blocks:
            x, _ = block(x, mask)
        return self.norm(x) * valid[..., None], valid

    def load_pretrained(self, path: str | os.PathLike) -> None:
        """Load weights saved from a ``TextEncoder`` of the same sizes (``torch.save(enc.state_dict())``)
        from a local file. Nothing is ever downloaded.

        :raises FileNotFoundError: if ``path`` does not exist.
        :raises ValueError: if the file does not hold a matching state dict.
        """
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no pretrained text encoder at {path!s}")
        state = torch.load(path, map_location="cpu", weights_only=True)
        try:
            self.load_state_dict(state)
        except RuntimeError as e:
            raise ValueError(f"{path!s} is not a TextEncoder state dict of this config: {e}") from e
