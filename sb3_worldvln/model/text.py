"""Instruction encoder: embeddings of hashed sub-word ids and a small transformer."""

from __future__ import annotations

import os

import torch
from torch import nn

from sb3_worldvln.model.config import WorldVLNConfig
from sb3_worldvln.model.layers import Block, sincos_1d


class TextEncoder(nn.Module):
    """Encodes instruction ids (B, L) int64 (0 = padding) into (B, L, text_width) and a validity mask.

    Padding positions are masked out of attention and their outputs are zero. Ids are hashed words
    and single digits (see ``sb3_worldvln.envs.text``), so the embedding table has exactly
    ``vocab_size`` rows and nothing depends on a fitted vocabulary.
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
