"""Instruction encoder: word embeddings (learned, pretrained GloVe vectors, or MiniLM's frozen
contextual token outputs) and a small transformer."""

from __future__ import annotations

import functools
import io
import math
import os
from pathlib import Path

import numpy as np
import torch
from torch import nn

from sb3_worldvln.data_files import read_pinned
from sb3_worldvln.model.config import WorldVLNConfig
from sb3_worldvln.model.layers import Block, sincos_1d
from sb3_worldvln.model.minilm import MINILM_WIDTH, MiniLMEncoder

NUMBER_PERIODS = (10.0, 30.0, 90.0, 360.0)
"""Periods of the sine-cosine features of a number's value (:func:`number_features`)."""
NUMBER_FEATURES = 2 + 2 * len(NUMBER_PERIODS)

PRETRAINED_TABLES: dict[str, tuple[str, str]] = {
    "glove": ("glove_6b_50d.npy", "778d3f7f67fc385d220032c607a4dfbd6ab05b3da8f394923a80b1c6ad8db7e9"),
}
"""Pretrained text embedding -> (file in ``sb3_worldvln/model/data``, its SHA-256). The GloVe table
is ``(50050, 50) float16``, row i the vector of tokenizer ``glove-v1``'s id i (built by
``tools/build_glove_table.py`` from GloVe 6B, public domain under the ODC PDDL)."""


@functools.cache
def _read_table(name: str) -> np.ndarray:
    filename, digest = PRETRAINED_TABLES[name]
    data = read_pinned(Path(__file__).parent / "data" / filename, digest, f"the {name!r} table this version ships")
    table = np.load(io.BytesIO(data)).astype(np.float32)
    # Unit mean norm over the words, so the projection starts at the scale of a learned embedding.
    return table / np.linalg.norm(table[table.any(1)], axis=1).mean()


def pretrained_table(name: str) -> torch.Tensor:
    """(V, D) float32 word vectors of pretrained embedding ``name`` (rows = tokenizer ids), read from
    the package's own data (nothing is downloaded), scaled to unit mean norm."""
    return torch.from_numpy(_read_table(name).copy())


class PretrainedEmbedding(nn.Module):
    """Frozen pretrained word vectors through a trainable projection, plus a trained embedding of
    the reserved ids (digits, punctuation), whose pretrained vectors say little about magnitudes.

    :param table: (V, D) pretrained vectors, row = token id.
    :param width: output width.
    :param num_reserved: ids below this get the trained embedding too.
    :param finetune_scale: 0 keeps ``table`` fixed; s > 0 adds a trained offset times s, so the
        vectors move at s times the optimiser's step (Adam's steps are scale-free: a smaller
        learning rate for one group would be lost to SB3's schedule, which sets every group's rate).
    """

    def __init__(self, table: torch.Tensor, width: int, num_reserved: int, finetune_scale: float = 0.0) -> None:
        super().__init__()
        self.register_buffer("table", table, persistent=False)
        self.finetune_scale = finetune_scale
        self.offset = nn.Parameter(torch.zeros_like(table)) if finetune_scale > 0 else None
        self.project = nn.Linear(table.shape[1], width)
        self.reserved = nn.Embedding(num_reserved, width, padding_idx=0)

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        """:param ids: (B, L) int64. :return: (B, L, width)."""
        vectors = self.table[ids]
        if self.offset is not None:
            vectors = vectors + self.finetune_scale * self.offset[ids]
        is_reserved = ids < self.reserved.num_embeddings
        return self.project(vectors) + self.reserved(ids * is_reserved) * is_reserved[..., None]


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


class MiniLMEmbedding(nn.Module):
    """all-MiniLM-L6-v2's frozen token outputs (:class:`~sb3_worldvln.model.minilm.MiniLMEncoder`,
    cached per distinct instruction) through a trained projection to ``width``.

    The encoder's weights are non-persistent: never in the state dict, rebuilt from the package.
    """

    def __init__(self, width: int) -> None:
        super().__init__()
        self.encoder = MiniLMEncoder()
        self.project = nn.Linear(MINILM_WIDTH, width)

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        """:param ids: (B, L) int64 ``minilm-v1`` ids. :return: (B, L, width)."""
        return self.project(self.encoder(ids))


class TextEncoder(nn.Module):
    """Encodes instruction ids (B, L) int64 (0 = padding) into (B, L, text_width) and a validity mask.

    Padding positions are masked out of attention and their outputs are zero. Ids are words and
    single digits (see ``sb3_worldvln.envs.text``); ``config.text_embedding`` says whether their
    vectors are learned from scratch (any tokenizer) or GloVe's (:class:`PretrainedEmbedding`, for
    tokenizer ``glove-v1``), whose neighbours make a synonym never seen in training read like its
    word, or MiniLM's frozen contextual token outputs (:class:`MiniLMEmbedding`, for tokenizer
    ``minilm-v1``, word pieces in ``[CLS] ... [SEP]``), which read a word in its sentence. The
    transformer above them keeps word order ("left of" vs "right of"). With ``config.number_embedding``
    every token of a number also gets an MLP embedding of the number's value, zero at initialisation:
    from digit embeddings alone the model has to learn place value, and did not in stage 1's budget.
    """

    def __init__(self, config: WorldVLNConfig) -> None:
        super().__init__()
        self.config = config
        if config.text_embedding == "learned":
            self.embedding = nn.Embedding(config.vocab_size, config.text_width, padding_idx=0)
        elif config.text_embedding == "minilm":
            self.embedding = MiniLMEmbedding(config.text_width)
        else:
            table = pretrained_table(config.text_embedding)
            if table.shape[0] != config.vocab_size:
                raise ValueError(f"the {config.text_embedding!r} table has {table.shape[0]} rows but "
                                 f"vocab_size={config.vocab_size}; is the tokenizer the env's?")
            self.embedding = PretrainedEmbedding(table, config.text_width, config.num_reserved_ids,
                                                 config.text_finetune_scale)
        position = sincos_1d(config.instruction_len, config.text_width)
        self.register_buffer("position", position, persistent=False)
        self.blocks = nn.ModuleList(
            Block(config.text_width, config.text_heads, config.dropout) for _ in range(config.text_layers)
        )
        self.norm = nn.LayerNorm(config.text_width)
        # Which ids training has shown the encoder (set in training-mode forwards): a learned
        # embedding of an id it never saw is its random initialisation, so such words are unknown.
        self.register_buffer("trained_ids", torch.zeros(config.vocab_size, dtype=torch.bool))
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
        # Both ends in one host sync (a GPU forward would otherwise wait twice).
        low, high = torch.stack(torch.aminmax(ids)).tolist() if ids.numel() else (0, 0)
        if low < 0 or high >= self.config.vocab_size:
            raise ValueError(
                f"instruction ids must be in [0, {self.config.vocab_size}), got {low} to {high}; "
                "is vocab_size the env's?"
            )
        valid = ids != 0
        if self.training:
            self.trained_ids[ids] = True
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

    def clear_cache(self) -> None:
        """Forget the frozen encoder's cached instructions, if the embedding has one (MiniLM)."""
        encoder = getattr(self.embedding, "encoder", None)
        if encoder is not None:
            encoder.clear_cache()

    def known_ids(self, ids: torch.Tensor) -> torch.Tensor:
        """Bool mask like ``ids``: True where the encoder has a meaningful vector for the id. With
        pretrained vectors that is every id but ``unknown_id``; with a learned table, the ids training
        showed it."""
        if self.config.text_embedding == "learned":
            return self.trained_ids[ids]
        return ids != self.config.unknown_id

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # A model saved before ``trained_ids`` existed: nothing is known to be unseen.
        state_dict.setdefault(prefix + "trained_ids", torch.ones_like(self.trained_ids))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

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
