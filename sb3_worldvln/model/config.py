"""Validated configuration of the WorldVLN model, with ``tiny`` / ``small`` / ``base`` presets.

Everything that sizes a module lives here: image size, frames per observation, K, A, vocabulary,
instruction length, widths and depths. Nothing in :mod:`sb3_worldvln.model` hard-codes 64x64 or
K = 8; the SB3 policy fills the space-derived fields (image size, K, A, ...) from the env's spaces.
"""

from __future__ import annotations

import argparse
import ast
from dataclasses import asdict, dataclass, fields, replace

ACTION_HEADS = ("categorical", "gaussian")
QUANTIZER_CODEBOOKS = ("shared", "per_scale")
DEAD_CODE_POOLS = ("finest", "all")
TEXT_EMBEDDINGS = ("learned", "glove", "minilm")
PRETRAINED_TOKENIZERS = {"glove": "glove-v1", "minilm": "minilm-v1"}
"""Pretrained text embedding -> the instruction tokenizer whose ids index its rows."""
TOKENIZER_SPECIAL_IDS = {"minilm-v1": {"first_digit_id": 1014, "decimal_point_id": 1012, "unknown_id": 100}}
"""Tokenizers whose digit, decimal-point and unknown ids are not the hashed/GloVe reserved ones
(``sb3_worldvln.envs.text``: BERT's ``"0"``..``"9"`` are 1014-1023, ``"."`` 1012, ``[UNK]`` 100)."""
_DEFAULT_SPECIAL_IDS = {"first_digit_id": 2, "decimal_point_id": 12, "unknown_id": 1}


@dataclass
class WorldVLNConfig:
    """Sizes of the tokenizer, text encoder, world model, action decoder and teacher.

    Observation and action (the policy derives these from the env's spaces):

    :param height, width: frame size, pixels; multiples of ``spatial_downsample``.
    :param context_frames: recent frames after the first one, T_ctx = 1 + context_frames; a multiple
        of ``temporal_downsample`` (the causal tokenizer encodes groups of that many frames).
    :param segment_len: K, waypoints (and rendered frames) per decision segment; a multiple of
        ``temporal_downsample``.
    :param action_dim: A, values per waypoint (4 for UAV tasks, 2 for highway).
    :param instruction_len: L, token ids per instruction.
    :param vocab_size: instruction id vocabulary size (id 0 is padding).
    :param tokenizer: versioned name of the env's instruction tokenizer (``"hashed-v1"``,
        ``"glove-v1"``: ``sb3_worldvln.envs.text``), from the observation space.
    :param state_dim: length of the ``state`` observation vector (0: no state input).

    Video tokenizer:

    :param spatial_downsample: spatial compression (a power of two, 2 to 32).
    :param temporal_downsample: frames per latent frame after the first frame (1 to 8).
    :param tokenizer_channels: channels of the first encoder stage (doubled per stage, capped at 4x).
    :param latent_dim: channels of the continuous latent and of the code vectors.
    :param codebook_size: codes per codebook.
    :param codebook: ``"shared"`` (one codebook for every scale) or ``"per_scale"``.
    :param scales: side lengths of the residual quantisation grids, coarse to fine, the last equal to
        the larger latent side; ``None`` = powers of two up to it (1, 2, 4, 8 for a 64x64 frame).
    :param commitment_weight: beta of the commitment loss.
    :param dead_code_threshold: while the tokenizer trains, a code whose share of the assignments
        (moving average) falls below this fraction of the uniform share 1 / ``codebook_size`` is
        restarted at a residual vector of the current batch's finest scale (0 disables). Without
        restarts the codebook collapsed to a handful of codes (see docs/training.md).
    :param dead_code_pool: where a dead code restarts: ``"finest"`` (on a residual of the finest scale
        that uses its codebook) or ``"all"`` (of any scale, the behaviour before; a code restarted on a
        coarse residual could collapse the whole tokenizer, see ``MultiScaleQuantizer``). Training only.

    Text encoder:

    :param text_width, text_layers, text_heads: width, transformer layers and heads.
    :param number_embedding: add an embedding of each number's value to its digit tokens (see
        :func:`~sb3_worldvln.model.text.number_values`). Instructions spell magnitudes digit by digit,
        and without it a stage-1 policy rotated about the same angle whatever the number said.
    :param first_digit_id, decimal_point_id: the instruction tokenizer's ids of digit 0 (digits 0-9 are
        consecutive from it) and of a decimal point; the defaults are ``sb3_worldvln.envs.text``'s
        reserved ids, replaced by the tokenizer's own for one listed in :data:`TOKENIZER_SPECIAL_IDS`
        (``minilm-v1``, whose ``"."`` is both decimal point and sentence end).
    :param text_embedding: where word vectors come from: ``"learned"`` (a table trained from
        scratch), ``"glove"`` (the GloVe 6B 50-d vectors shipped with the package, through a trainable
        projection; needs tokenizer ``glove-v1``), ``"minilm"`` (all-MiniLM-L6-v2's frozen contextual
        token outputs through a trainable projection, ``sb3_worldvln.model.minilm``; needs tokenizer
        ``minilm-v1`` and the ``minilm`` extra), or ``"auto"`` (the pretrained embedding of the
        tokenizer, ``"learned"`` for ``hashed-v1``).
    :param text_finetune_scale: with pretrained vectors, 0 keeps them frozen; s > 0 trains a
        zero-initialised offset that is multiplied by s, so the vectors move at s times the
        optimiser's rate whatever the optimiser.
    :param num_reserved_ids: ids below this are padding, digits and punctuation (the tokenizer's
        reserved ids); with pretrained vectors they also get a trained embedding of their own.
    :param unknown_id: the tokenizer's id of a word outside its vocabulary (``[UNK]`` = 100 for
        ``minilm-v1``).

    World model:

    :param wm_width, wm_layers, wm_heads: width, transformer layers and heads.
    :param max_clips: clips per sequence the clip-position table holds (first frame included).
    :param full_sequence: the paper's ablation: every target clip is predicted from the instruction,
        state and first frame only (real observations after the first frame never enter the context).
    :param direct_mapping: the direct-mapping (VLA) variant of the comparison: nothing about the future
        is predicted; the action decoder reads the last observed latent held still in place of a
        predicted clip, and the world model's pooled context features as its world state (requires
        ``decoder_world_state``; stage 1 then trains no L_wm). Same tokenizer, text encoder and action
        head as the world-action model.
    :param frame_stem_downsample: 0 (off), or the spatial compression (a power of two dividing
        ``height`` and ``width``) of a trainable convolution whose tokens of each observed clip's newest
        raw frame join that clip's summary (:class:`~sb3_worldvln.model.world_model.FrameStem`): what
        the observation shows reaches the world model past the tokenizer's bottleneck, at
        (height / it) x (width / it) more tokens per observed clip.
    :param temperature: token sampling temperature (> 0).
    :param top_k: sample among the k most likely tokens (0 = all).

    Action decoder and teacher:

    :param decoder_width, decoder_layers, decoder_heads: width, factorised attention blocks, heads
        (the teacher uses the same sizes so its blocks can initialise the decoder's).
    :param decoder_patch: latent cells per side of one decoder token (the teacher's patch is
        ``decoder_patch * spatial_downsample`` pixels, so both see the same token grid).
    :param decoder_world_state: the decoder also reads the world model's final hidden state at the
        predicted clip (pooled, added to every decoder token through a zero-initialised projection).
        Without it the instruction reaches the actions only through the predicted code vectors, and
        stage 1 on this CPU stayed near 0% SR even on text-only classes (Shift, Rotate); see docs/training.md.
    :param action_head: ``"categorical"`` (bins per action value, the default) or ``"gaussian"``.
    :param n_bins: equal bins over [-1, 1] per action value (odd, so one bin is centred on 0).
    :param hl_gauss_sigma: HL-Gauss soft target width, in bin widths.
    :param value_hidden: hidden units of the value head.
    :param dropout: dropout in every transformer.
    """

    height: int = 64
    width: int = 64
    context_frames: int = 8
    segment_len: int = 8
    action_dim: int = 4
    instruction_len: int = 48
    vocab_size: int = 4096
    tokenizer: str = "hashed-v1"
    state_dim: int = 6

    spatial_downsample: int = 8
    temporal_downsample: int = 4
    tokenizer_channels: int = 32
    latent_dim: int = 32
    codebook_size: int = 512
    codebook: str = "shared"
    scales: tuple[int, ...] | None = None
    commitment_weight: float = 0.25
    dead_code_threshold: float = 0.1
    dead_code_pool: str = "finest"

    text_width: int = 128
    text_layers: int = 2
    text_heads: int = 4
    number_embedding: bool = False
    first_digit_id: int = 2
    decimal_point_id: int = 12
    text_embedding: str = "auto"
    text_finetune_scale: float = 0.0
    num_reserved_ids: int = 32
    unknown_id: int = 1

    wm_width: int = 128
    wm_layers: int = 4
    wm_heads: int = 4
    max_clips: int = 8
    full_sequence: bool = False
    direct_mapping: bool = False
    frame_stem_downsample: int = 0
    temperature: float = 1.0
    top_k: int = 0

    decoder_width: int = 128
    decoder_layers: int = 2
    decoder_heads: int = 4
    decoder_patch: int = 2
    decoder_world_state: bool = True
    action_head: str = "categorical"
    n_bins: int = 21
    hl_gauss_sigma: float = 0.75
    value_hidden: int = 128
    dropout: float = 0.0

    def __post_init__(self) -> None:
        _check_int("spatial_downsample", self.spatial_downsample, 2, 32)
        if self.spatial_downsample & (self.spatial_downsample - 1):
            raise ValueError(f"spatial_downsample={self.spatial_downsample} must be a power of two (2 to 32)")
        _check_int("temporal_downsample", self.temporal_downsample, 1, 8)
        for name in ("height", "width"):
            value = getattr(self, name)
            _check_int(name, value, self.spatial_downsample, 1024)
            if value % self.spatial_downsample:
                raise ValueError(
                    f"{name}={value} must be a multiple of spatial_downsample={self.spatial_downsample}"
                )
        for name in ("context_frames", "segment_len"):
            value = getattr(self, name)
            _check_int(name, value, 1, 256)
            if value % self.temporal_downsample:
                raise ValueError(
                    f"{name}={value} must be a multiple of temporal_downsample={self.temporal_downsample} "
                    "(the causal tokenizer encodes whole groups of frames; pad the clip or change one)"
                )
        _check_int("action_dim", self.action_dim, 1, 64)
        _check_int("instruction_len", self.instruction_len, 1, 4096)
        _check_int("vocab_size", self.vocab_size, 2, 1 << 24)
        _check_int("state_dim", self.state_dim, 0, 1024)
        special = {k: getattr(self, k) for k in _DEFAULT_SPECIAL_IDS}
        if self.tokenizer in TOKENIZER_SPECIAL_IDS and special == _DEFAULT_SPECIAL_IDS:
            # The defaults are the hashed/GloVe ids, meaningless for this tokenizer: use its own.
            for key, value in TOKENIZER_SPECIAL_IDS[self.tokenizer].items():
                setattr(self, key, value)
        _check_int("first_digit_id", self.first_digit_id, 1, self.vocab_size - 10)
        _check_int("decimal_point_id", self.decimal_point_id, 1, self.vocab_size - 1)
        if self.first_digit_id <= self.decimal_point_id < self.first_digit_id + 10:
            raise ValueError(f"decimal_point_id={self.decimal_point_id} is one of the digit ids "
                             f"{self.first_digit_id}..{self.first_digit_id + 9}")
        self._check_text_embedding()
        _check_int("tokenizer_channels", self.tokenizer_channels, 1, 1024)
        _check_int("latent_dim", self.latent_dim, 1, 1024)
        _check_int("codebook_size", self.codebook_size, 2, 1 << 20)
        if self.codebook not in QUANTIZER_CODEBOOKS:
            raise ValueError(f"codebook={self.codebook!r} is not valid; choose one of {QUANTIZER_CODEBOOKS}")
        side = max(self.latent_height, self.latent_width)
        if self.scales is None:
            self.scales = _default_scales(side)
        else:
            self.scales = tuple(int(s) for s in self.scales)
        if not self.scales or any(b <= a for a, b in zip(self.scales, self.scales[1:])) or self.scales[0] < 1:
            raise ValueError(f"scales={self.scales} must be strictly increasing positive side lengths")
        if self.scales[-1] != side:
            raise ValueError(
                f"scales={self.scales} must end at the larger latent side {side} "
                f"(= max(height, width) / spatial_downsample); leave scales=None for powers of two"
            )
        if not self.commitment_weight >= 0:
            raise ValueError(f"commitment_weight={self.commitment_weight} must be >= 0")
        if self.dead_code_pool not in DEAD_CODE_POOLS:
            raise ValueError(f"dead_code_pool={self.dead_code_pool!r} is not valid; choose one of {DEAD_CODE_POOLS}")
        if not 0 <= self.dead_code_threshold < 1:
            raise ValueError(f"dead_code_threshold={self.dead_code_threshold} must be in [0, 1)")
        for prefix in ("text", "wm", "decoder"):
            width, layers, heads = (getattr(self, f"{prefix}_{k}") for k in ("width", "layers", "heads"))
            _check_int(f"{prefix}_width", width, 2, 16384)
            _check_int(f"{prefix}_layers", layers, 1, 256)
            _check_int(f"{prefix}_heads", heads, 1, 256)
            if width % heads:
                raise ValueError(f"{prefix}_width={width} must be a multiple of {prefix}_heads={heads}")
        if self.wm_width % 4:
            raise ValueError(f"wm_width={self.wm_width} must be a multiple of 4 (2D sine-cosine positions)")
        _check_int("max_clips", self.max_clips, 2, 4096)
        if self.num_context_clips + 1 > self.max_clips:
            raise ValueError(
                f"max_clips={self.max_clips} is too small: the policy's window holds "
                f"{self.num_context_clips + 1} clips (first frame, context clips, target)"
            )
        if self.direct_mapping and self.full_sequence:
            raise ValueError("direct_mapping=True predicts no clips, so full_sequence=True has no meaning; set one")
        if self.direct_mapping and not self.decoder_world_state:
            raise ValueError(
                "direct_mapping=True needs decoder_world_state=True: the held latent carries no instruction, "
                "so the decoder would never see the text"
            )
        stem = self.frame_stem_downsample
        if stem and (not isinstance(stem, int) or isinstance(stem, bool) or stem < 2 or stem & (stem - 1)
                     or self.height % stem or self.width % stem):
            raise ValueError(f"frame_stem_downsample={stem!r} must be 0 (off) or a power of two >= 2 that "
                             f"divides height={self.height} and width={self.width}")
        if not self.temperature > 0:
            raise ValueError(f"temperature={self.temperature} must be > 0")
        _check_int("top_k", self.top_k, 0, self.codebook_size)
        _check_int("decoder_patch", self.decoder_patch, 1, min(self.latent_height, self.latent_width))
        if self.latent_height % self.decoder_patch or self.latent_width % self.decoder_patch:
            raise ValueError(
                f"decoder_patch={self.decoder_patch} must divide the latent grid "
                f"{self.latent_height}x{self.latent_width}"
            )
        if self.action_head not in ACTION_HEADS:
            raise ValueError(f"action_head={self.action_head!r} is not valid; choose one of {ACTION_HEADS}")
        _check_int("n_bins", self.n_bins, 3, 1025)
        if self.n_bins % 2 == 0:
            raise ValueError(f"n_bins={self.n_bins} must be odd so that one bin is centred on 0 (3 to 1025)")
        if not 0 < self.hl_gauss_sigma <= 10:
            raise ValueError(f"hl_gauss_sigma={self.hl_gauss_sigma} is out of range; valid: (0, 10] bins")
        _check_int("value_hidden", self.value_hidden, 1, 16384)
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout={self.dropout} is out of range; valid: [0, 1)")

    def _check_text_embedding(self) -> None:
        if self.text_embedding == "auto":
            by_tokenizer = {t: e for e, t in PRETRAINED_TOKENIZERS.items()}
            self.text_embedding = by_tokenizer.get(self.tokenizer, "learned")
        if self.text_embedding not in TEXT_EMBEDDINGS:
            raise ValueError(f"text_embedding={self.text_embedding!r} is not one of {('auto', *TEXT_EMBEDDINGS)}")
        wanted = PRETRAINED_TOKENIZERS.get(self.text_embedding)
        if wanted is not None and self.tokenizer != wanted:
            raise ValueError(
                f"text_embedding={self.text_embedding!r} reads ids of tokenizer {wanted!r}, but the env's "
                f"instructions come from {self.tokenizer!r}: make the env with tokenizer="
                f"{wanted.split('-')[0]!r}, or use text_embedding='learned'"
            )
        if not self.text_finetune_scale >= 0:
            raise ValueError(f"text_finetune_scale={self.text_finetune_scale!r} must be >= 0 (0 = frozen)")
        _check_int("num_reserved_ids", self.num_reserved_ids, 1, self.vocab_size)
        _check_int("unknown_id", self.unknown_id, 0, self.vocab_size - 1)

    @property
    def num_frames(self) -> int:
        """T_ctx, frames in an observation: the first frame plus ``context_frames`` recent ones."""
        return 1 + self.context_frames

    @property
    def latent_height(self) -> int:
        return self.height // self.spatial_downsample

    @property
    def latent_width(self) -> int:
        return self.width // self.spatial_downsample

    @property
    def clip_latent_frames(self) -> int:
        """Latent frames of one K-frame segment (K / temporal_downsample)."""
        return self.segment_len // self.temporal_downsample

    @property
    def num_context_clips(self) -> int:
        """Clips of recent context after the first frame in the policy's window (the oldest may be
        partial): ceil(context_frames / segment_len)."""
        return -(-self.context_frames // self.segment_len)

    @property
    def scale_grids(self) -> tuple[tuple[int, int], ...]:
        """(rows, cols) of each quantisation scale; non-square latents shrink the shorter side."""
        side = max(self.latent_height, self.latent_width)
        return tuple(
            (max(1, round(s * self.latent_height / side)), max(1, round(s * self.latent_width / side)))
            for s in self.scales
        )

    @property
    def tokens_per_latent_frame(self) -> int:
        """Tokens of one latent frame, all scales (21 for a 4x4 latent at scales 1, 2, 4)."""
        return sum(rows * cols for rows, cols in self.scale_grids)

    @property
    def decoder_grid(self) -> tuple[int, int]:
        """(rows, cols) of the action decoder's and teacher's spatial token grid."""
        return self.latent_height // self.decoder_patch, self.latent_width // self.decoder_patch

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]


PRESETS: dict[str, dict] = {
    # Fast tests on 2 CPU cores: every module one layer, width 32.
    "tiny": dict(
        tokenizer_channels=8, latent_dim=8, codebook_size=32, text_width=32, text_layers=1, text_heads=2,
        wm_width=32, wm_layers=1, wm_heads=2, decoder_width=32, decoder_layers=1, decoder_heads=2,
        value_hidden=32,
    ),
    # CPU default, sized so that stage 1 learns within minutes on 2 cores: a 16x spatial tokenizer
    # keeps a 64x64 frame at 4x4 latent cells (21 tokens per latent frame instead of 85 at 8x), and
    # width 64 / 2 layers per module. At the dataclass defaults (8x, width 128, 3.2M parameters) the
    # main phase ran 7.8 samples/s on one thread and 30 minutes ended at 0% SR; this runs ~115.
    "small": dict(
        spatial_downsample=16, decoder_patch=1, tokenizer_channels=16, latent_dim=16, codebook_size=256,
        text_width=64, text_layers=2, text_heads=4, wm_width=64, wm_layers=2, wm_heads=4, decoder_width=64,
        decoder_layers=2, decoder_heads=4, value_hidden=64,
    ),
    # GPU.
    "base": dict(
        tokenizer_channels=64, latent_dim=64, codebook_size=4096, text_width=256, text_layers=4,
        text_heads=8, wm_width=512, wm_layers=12, wm_heads=8, decoder_width=256, decoder_layers=4,
        decoder_heads=8, value_hidden=256,
    ),
}


#: Config fields added after zips were first saved, each with the value that every zip saved before the
#: field existed was built with (the digit ids only matter with ``number_embedding``).
FIELDS_ADDED_LATER: dict[str, object] = {
    "dead_code_pool": "all", "number_embedding": False, "frame_stem_downsample": 0,
    "first_digit_id": WorldVLNConfig.first_digit_id, "decimal_point_id": WorldVLNConfig.decimal_point_id,
    "tokenizer": "hashed-v1", "text_embedding": "learned", "text_finetune_scale": 0.0, "num_reserved_ids": 32,
    "unknown_id": 1,
}


def with_fields_added_later(overrides: dict) -> dict:
    """``overrides`` with the :data:`FIELDS_ADDED_LATER` they lack filled in, if they are a saved zip's
    spelled-out config (``WorldVLNPolicy.resolved_kwargs``: every other field is there); other
    overrides are returned unchanged.

    A zip names every field of its day, so one that lacks a field predates it and was built with the
    value listed here: without this, a default changed later would rebuild another model than it saved.
    """
    others = set(WorldVLNConfig.field_names()) - set(FIELDS_ADDED_LATER)
    if not others <= set(overrides):
        return overrides
    return {**FIELDS_ADDED_LATER, **overrides}


def make_config(preset: str = "small", **overrides) -> WorldVLNConfig:
    """The ``preset`` configuration with ``overrides`` applied (and validated).

    :raises ValueError: for an unknown preset or an override key that is not a config field.
    """
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is not valid; choose one of {tuple(PRESETS)}")
    valid = WorldVLNConfig.field_names()
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ValueError(f"unknown WorldVLNConfig keys {unknown}; valid keys: {valid}")
    return WorldVLNConfig(**{**PRESETS[preset], **overrides})


def config_with(config: WorldVLNConfig, **changes) -> WorldVLNConfig:
    """A validated copy of ``config`` with ``changes`` (``scales`` is re-derived unless given)."""
    if "scales" not in changes and any(k in changes for k in ("height", "width", "spatial_downsample")):
        changes["scales"] = None
    return replace(config, **changes)


def model_override(item: str) -> tuple[str, object]:
    """argparse type of ``--model NAME=VALUE`` (``sft``, ``bench policy``): ``"codebook='per_scale'"`` ->
    ``("codebook", "per_scale")``.

    The value is a Python literal (strings need quotes); the name must be a :class:`WorldVLNConfig` field.

    :raises argparse.ArgumentTypeError: naming the item and what is valid, which argparse prints as one line.
    """
    name, sep, value = (part.strip() for part in item.partition("="))
    if not sep:
        raise argparse.ArgumentTypeError(f"model override {item!r} is not name=value")
    valid = WorldVLNConfig.field_names()
    if name not in valid:
        raise argparse.ArgumentTypeError(f"model override {item!r}: {name!r} is not a WorldVLNConfig field; "
                                         f"valid: {', '.join(valid)}")
    try:
        return name, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        raise argparse.ArgumentTypeError(f"model override {item!r}: {value!r} is not a Python literal "
                                         "(quote strings: codebook='per_scale'; booleans are True and False)"
                                         ) from None


def _default_scales(side: int) -> tuple[int, ...]:
    """Powers of two below ``side``, then ``side`` itself: 8 -> (1, 2, 4, 8), 6 -> (1, 2, 4, 6)."""
    scales = [1]
    while scales[-1] * 2 < side:
        scales.append(scales[-1] * 2)
    return tuple(scales) if scales[-1] == side else (*scales, side)


def _check_int(name: str, value, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name}={value!r} must be an integer in {low} to {high}")
    if not low <= value <= high:
        raise ValueError(f"{name}={value!r} is out of range; valid: {low} to {high}")
