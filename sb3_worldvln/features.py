"""SB3 features extractor for WorldVLN observations: tokenizer, text encoder and world-model context."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from sb3_worldvln.envs.spaces import instruction_tokenizer
from sb3_worldvln.model.config import WorldVLNConfig, make_config
from sb3_worldvln.model.text import TextEncoder
from sb3_worldvln.model.tokenizer import VideoTokenizer
from sb3_worldvln.model.world_model import WorldModel, WorldModelCache

_EXPECTED = (
    "a Dict observation space with 'frames' Box(0, 255, (T, H, W, 3), uint8) (first frame then recent "
    "frames), 'instruction' Box(0, vocab_size - 1, (L,)) token ids (an InstructionIds space names their "
    "tokenizer; a plain Box means 'hashed-v1') and optionally 'state' Box((S,))"
)


def config_for_spaces(
    observation_space: spaces.Space, action_space: spaces.Space | None = None, preset: str = "small", **overrides
) -> WorldVLNConfig:
    """The ``preset`` config sized by the env's spaces (frame size, T_ctx, L, vocabulary, state, K, A).

    :raises ValueError: if a space is not what WorldVLN handles, or an override contradicts a space.
    """
    derived = spaces_fields(observation_space, action_space)
    for key, value in derived.items():
        if key in overrides and overrides[key] != value:
            raise ValueError(f"{key}={overrides[key]!r} contradicts the env's spaces, which give {key}={value!r}")
    return make_config(preset, **{**overrides, **derived})


def spaces_fields(observation_space: spaces.Space, action_space: spaces.Space | None = None) -> dict:
    """Config fields implied by the spaces; raises ValueError naming what is expected."""
    if not isinstance(observation_space, spaces.Dict):
        raise ValueError(f"WorldVLN expects {_EXPECTED}; got {observation_space}")
    missing = {"frames", "instruction"} - set(observation_space.spaces)
    if missing:
        raise ValueError(f"WorldVLN expects {_EXPECTED}; keys {sorted(missing)} are missing from {observation_space}")
    frames, instruction = observation_space["frames"], observation_space["instruction"]
    if not (isinstance(frames, spaces.Box) and len(frames.shape) == 4 and frames.shape[-1] == 3
            and frames.dtype == np.uint8):
        raise ValueError(f"WorldVLN expects {_EXPECTED}; 'frames' is {frames}")
    if not (isinstance(instruction, spaces.Box) and len(instruction.shape) == 1):
        raise ValueError(f"WorldVLN expects {_EXPECTED}; 'instruction' is {instruction}")
    fields = dict(
        context_frames=frames.shape[0] - 1,
        height=frames.shape[1],
        width=frames.shape[2],
        instruction_len=instruction.shape[0],
        vocab_size=int(np.max(instruction.high)) + 1,
        tokenizer=instruction_tokenizer(instruction),
        state_dim=0,
    )
    if "state" in observation_space.spaces:
        state = observation_space["state"]
        if not (isinstance(state, spaces.Box) and len(state.shape) == 1):
            raise ValueError(f"WorldVLN expects {_EXPECTED}; 'state' is {state}")
        fields["state_dim"] = state.shape[0]
    extra = set(observation_space.spaces) - {"frames", "instruction", "state"}
    if extra:
        raise ValueError(f"WorldVLN expects {_EXPECTED}; it cannot use keys {sorted(extra)}")
    if action_space is not None:
        if not (isinstance(action_space, spaces.Box) and len(action_space.shape) == 2):
            raise ValueError(f"WorldVLN expects a Box(-1, 1, (K, A)) action space; got {action_space}")
        if not (np.all(action_space.low == -1) and np.all(action_space.high == 1)):
            raise ValueError(f"WorldVLN expects actions normalised to [-1, 1]; got {action_space}")
        fields["segment_len"], fields["action_dim"] = (int(n) for n in action_space.shape)
    return fields


@dataclass
class ObservationContext:
    """What the policy needs from one batch of observations.

    :param cache: world-model KV cache of the instruction, state and observed clips.
    :param features: (B, wm_width) pooled context features (the extractor's ``forward`` output).
    :param last_latent: (B, 1, C, h, w) latest observed latent frame (the action decoder's reference).
    """

    cache: WorldModelCache
    features: torch.Tensor
    last_latent: torch.Tensor


@dataclass
class WorldModelInputs:
    """One batch as the world model reads it (:meth:`WorldVLNExtractor.world_model_inputs`).

    :param text: (B, L', text_width) encoded instruction, L' <= L the columns some instruction uses.
    :param text_mask: (B, L') bool, True at real tokens.
    :param state: (B, S), or None when the model reads no state.
    :param tokens: per clip (first frame, then clips oldest first), per scale (B, t_c, rows, cols) int64.
    :param latents: per clip (B, t_c, C, h, w) quantised latents, split as ``tokens``.
    :param end_frames: per observed clip its newest frame (B, H, W, 3) in [0, 255]; None without a frame
        stem (or without frames).
    """

    text: torch.Tensor
    text_mask: torch.Tensor
    state: torch.Tensor | None
    tokens: list[list[torch.Tensor]]
    latents: list[torch.Tensor]
    end_frames: list[torch.Tensor] | None


class WorldVLNExtractor(BaseFeaturesExtractor):
    """Encodes a WorldVLN Dict observation; ``forward`` gives the world model's pooled context features.

    * ``frames`` (B, T, H, W, 3) in [0, 255] (SB3 hands them over as float; this module does the / 255
      and the channel order itself, they are not an SB3 image space) are tokenized by the frozen
      causal tokenizer: the first frame is clip 0, the recent frames form the context clips (the
      oldest may be partial when T - 1 is not a multiple of K).
    * ``instruction`` ids arrive as float from SB3 buffers and are rounded to integers.
    * ``state`` (B, S) is one world-model prefix token.

    :param observation_space: the env's Dict space (see :func:`spaces_fields`).
    :param config: a sized :class:`WorldVLNConfig`; by default ``preset`` with ``config_overrides``,
        sized by the space.
    :param freeze_tokenizer: keep the tokenizer's weights fixed (the paper freezes its VAE).
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        config: WorldVLNConfig | None = None,
        freeze_tokenizer: bool = True,
        preset: str = "small",
        **config_overrides,
    ) -> None:
        derived = spaces_fields(observation_space)
        if config is None:
            config = config_for_spaces(observation_space, None, preset, **config_overrides)
        elif config_overrides:
            raise ValueError("pass either config or config overrides, not both")
        for key, value in derived.items():
            if getattr(config, key) != value:
                raise ValueError(f"config.{key}={getattr(config, key)!r} does not match the observation space: {value}")
        super().__init__(observation_space, features_dim=config.wm_width)
        self.config = config
        self.tokenizer = VideoTokenizer(config)
        self.text_encoder = TextEncoder(config)
        self.world_model = WorldModel(config)
        if freeze_tokenizer:
            self.tokenizer.requires_grad_(False)

    def _history_clips(self, n_history: int) -> list[tuple[int, int]]:
        """(start, end) latent-frame ranges of the clips among ``n_history`` latent frames after the
        first one, oldest first: ``clip_latent_frames`` each, counted back from the newest."""
        per_clip = self.config.clip_latent_frames
        return [(max(0, e - per_clip), e) for e in range(n_history, 0, -per_clip)][::-1]

    def split_clips(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Split (B, T_lat, ...) along latent frames into the first frame and clips of
        ``clip_latent_frames``, counted back from the newest (the oldest clip may be partial)."""
        history = x[:, 1:]
        return [x[:, :1], *(history[:, start:end] for start, end in self._history_clips(history.shape[1]))]

    def clip_end_frames(self, frames: torch.Tensor) -> list[torch.Tensor]:
        """The newest frame (B, H, W, 3) of each observed clip of ``frames`` (B, 1 + n * r, H, W, 3),
        as :meth:`split_clips` splits them: the first frame, then each context clip's last frame."""
        r = self.config.temporal_downsample
        ends = [end for _, end in self._history_clips((frames.shape[1] - 1) // r)]
        return [frames[:, 0], *(frames[:, end * r] for end in ends)]

    def clip_tokens(self, frames: torch.Tensor) -> list[list[torch.Tensor]]:
        """Tokens per clip, per scale (B, t_c, rows, cols) of a video (B, 1 + n * r, H, W, 3): the
        teacher-forcing input of :meth:`WorldModel.forward` (e.g. an observation's frames followed by
        the next segment's K frames gives [first frame, context clips..., target clip])."""
        return self._tokens_per_clip(self.tokenizer.encode(frames))

    def _tokens_per_clip(self, tokens: list[torch.Tensor]) -> list[list[torch.Tensor]]:
        """Per scale (B, T_lat, rows, cols) token ids -> per clip, per scale (B, t_c, rows, cols)."""
        return [list(scales) for scales in zip(*(self.split_clips(ids) for ids in tokens))]

    def clip_latents(self, frames: torch.Tensor) -> list[torch.Tensor]:
        """Observed clips (first frame, then context clips oldest first), each (B, t, C, h, w)."""
        return self.split_clips(self.tokenizer.embed(self.tokenizer.encode(frames)))

    def world_model_inputs(
        self,
        instruction: torch.Tensor,
        state: torch.Tensor | None = None,
        frames: torch.Tensor | None = None,
        tokens: list[torch.Tensor] | None = None,
    ) -> WorldModelInputs:
        """One batch as the world model reads it: the policy's :meth:`context` and stage 1's losses
        both go through here, so they split clips and trim instructions the same way.

        :param instruction: (B, L) token ids, 0 the padding (float from SB3 buffers is fine).
        :param state: (B, S), or None; ignored when ``config.state_dim == 0``.
        :param frames: (B, 1 + n * r, H, W, 3) observed frames in [0, 255]: tokenized when ``tokens`` is
            None, and the source of each observed clip's newest frame with a frame stem.
        :param tokens: per scale (B, T_lat, rows, cols) int64 token ids of the clips, e.g. a
            :class:`~sb3_worldvln.sft.data.TokenCache` batch, whose target clip follows the observed
            ones (default: ``frames`` tokenized).
        """
        # Trailing padding is masked everywhere, so dropping the columns no instruction uses is exact
        # and saves world-model tokens (most instructions use well under half of the L ids).
        # One host sync (nonzero and bool would make three): 1 + the last column any instruction uses.
        columns = torch.arange(1, instruction.shape[1] + 1, device=instruction.device)
        used = max(1, int((columns * (instruction != 0).any(0)).max())) if instruction.shape[1] else 1
        text, text_mask = self.text_encoder(instruction[:, :used])
        if tokens is None:
            if frames is None:
                raise ValueError("pass frames or tokens")
            tokens = self.tokenizer.encode(frames)
        end_frames = None
        if frames is not None and self.config.frame_stem_downsample:
            end_frames = self.clip_end_frames(frames)
        return WorldModelInputs(
            text=text,
            text_mask=text_mask,
            state=state if self.config.state_dim else None,
            tokens=self._tokens_per_clip(tokens),
            latents=self.split_clips(self.tokenizer.embed(tokens)),
            end_frames=end_frames,
        )

    def context(self, obs: dict[str, torch.Tensor]) -> ObservationContext:
        """Encode a (preprocessed) observation batch into the world model's cached context."""
        inputs = self.world_model_inputs(obs["instruction"], obs.get("state"), obs["frames"])
        cache = self.world_model.context(inputs.text, inputs.text_mask, inputs.state, inputs.latents,
                                         inputs.end_frames)
        return ObservationContext(cache, cache.features, inputs.latents[-1][:, -1:])

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, wm_width) pooled world-model context features."""
        return self.context(observations).features
