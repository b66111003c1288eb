"""Action decoder (latent -> K x A waypoint actions) and its video-to-action teacher.

Both share one token layout, (B, K + 1, P, D): K + 1 frame positions (the frame before the segment,
then the segment's K frames) times P = rows x cols spatial tokens (``config.decoder_grid``), and one
backbone design: blocks of factorised attention (temporal across the K + 1 positions of each spatial
token, then spatial across the P tokens of each frame), then an MLP head on each of the K segment
frames. The teacher (TSformer-VO style divided space-time attention) embeds raw frames with a patch
convolution; the decoder embeds latents (reshape, conv, temporal upsample, patch projection). Stage 1
trains the teacher on real frames, aligns the decoder's embedding tokens to the teacher's
(:func:`alignment_loss`), copies the teacher's backbone into the decoder
(:meth:`ActionDecoder.load_teacher_backbone`) and trains the decoder on latents and expert actions.

Action values are categorical by default: ``n_bins`` equal bins over [-1, 1] (odd, so the middle one
is centred on 0), trained with cross-entropy against HL-Gauss soft targets; the deterministic action
is the expected value. A Gaussian-mean head (L1 loss) is the alternative.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import nn

from sb3_worldvln.model.config import WorldVLNConfig
from sb3_worldvln.model.layers import Attention, sincos_1d, sincos_2d


def bin_centers(n_bins: int, device: torch.device | None = None) -> torch.Tensor:
    """(n_bins,) centres of equal bins over [-1, 1]."""
    return -1 + (torch.arange(n_bins, device=device, dtype=torch.float32) + 0.5) * (2.0 / n_bins)


def value_to_bin(values: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Index (int64, same shape) of the bin holding each value; values outside [-1, 1] go to the end bins."""
    idx = torch.floor((values.float() + 1) * (n_bins / 2.0)).long()
    return idx.clamp(0, n_bins - 1)


def hl_gauss_targets(values: torch.Tensor, n_bins: int, sigma_bins: float) -> torch.Tensor:
    """HL-Gauss soft targets (Imani & White 2018): the mass of N(value, sigma) in each bin, renormalised
    over [-1, 1].

    :param values: (...) targets in [-1, 1] (clamped). :param sigma_bins: sigma in bin widths.
    :return: (..., n_bins) probabilities.
    """
    width = 2.0 / n_bins
    edges = -1 + torch.arange(n_bins + 1, device=values.device, dtype=torch.float32) * width
    y = values.float().clamp(-1, 1)[..., None]
    cdf = 0.5 * (1 + torch.erf((edges - y) / (sigma_bins * width * math.sqrt(2))))
    mass = cdf[..., 1:] - cdf[..., :-1]
    return mass / mass.sum(-1, keepdim=True).clamp_min(1e-12)


def expected_action(logits: torch.Tensor) -> torch.Tensor:
    """Expected value of bin centres under softmax(logits): (..., n_bins) -> (...)."""
    return logits.softmax(-1) @ bin_centers(logits.shape[-1], logits.device)


def local_expected_action(logits: torch.Tensor, window: int = 1) -> torch.Tensor:
    """Expected bin centre over the most likely bin and its ``window`` neighbours on each side
    (renormalised): (..., n_bins) -> (...).

    Finer than the bin width like :func:`expected_action`, without its averaging of modes: where the
    head splits its mass between turning right (0.6) and left (0.25), the full expectation is a third
    of a turn that neither mode asks for; this stays at the likelier one.
    """
    n_bins = logits.shape[-1]
    offset = torch.arange(n_bins, device=logits.device) - logits.argmax(-1, keepdim=True)
    weights = logits.softmax(-1) * (offset.abs() <= window)
    return (weights / weights.sum(-1, keepdim=True)) @ bin_centers(n_bins, logits.device)


_CALIBRATION_GRID = 4001  # values of y in [-1, 1]: interpolation error < 1e-6 at 21 bins


@functools.lru_cache(maxsize=16)
def _expected_of_hl_gauss(n_bins: int, sigma_bins: float, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(grid values y, expected_action of their HL-Gauss targets f(y)), both (GRID,) float32 on
    ``device``: the map a perfectly fit binned head applies to its targets, increasing in y. Cached per
    device, so a GPU policy copies no grid per call."""
    y = torch.linspace(-1, 1, _CALIBRATION_GRID, device=device)
    return y, expected_action(hl_gauss_targets(y, n_bins, sigma_bins).clamp_min(1e-30).log())


def calibrated_expected_action(logits: torch.Tensor, sigma_bins: float) -> torch.Tensor:
    """:func:`expected_action` mapped back through the bias of the HL-Gauss targets it was trained on:
    (..., n_bins) -> (...), in [-1, 1].

    The soft target of a value near the end of [-1, 1] loses the Gaussian mass past the end, so even a
    perfect fit of the target 1.0 has expected value 0.934 (21 bins, sigma 0.75): full-speed waypoints
    fly 0.47 m instead of 0.5. Inverting that map f (linear interpolation on a fine grid; f(y) = y to
    within 0.001 for |y| <= 0.7) gives 1.0 back for it and leaves mid-range actions as they are.

    :param sigma_bins: the HL-Gauss width the head was trained with (``config.hl_gauss_sigma``).
    """
    grid, f = _expected_of_hl_gauss(logits.shape[-1], float(sigma_bins), logits.device)
    x = expected_action(logits).clamp(f[0], f[-1]).contiguous()
    hi = torch.searchsorted(f, x).clamp(1, len(f) - 1)
    f0, f1 = f[hi - 1], f[hi]
    return grid[hi - 1] + (x - f0) / (f1 - f0) * (grid[hi] - grid[hi - 1])


class FactorisedBlock(nn.Module):
    """Divided space-time attention block: temporal attention, spatial attention, MLP (pre-norm)."""

    def __init__(self, width: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm_t = nn.LayerNorm(width)
        self.attn_t = Attention(width, heads, dropout)
        self.norm_s = nn.LayerNorm(width)
        self.attn_s = Attention(width, heads, dropout)
        self.norm_m = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * width), nn.GELU(), nn.Dropout(dropout), nn.Linear(4 * width, width)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, P, D) -> (B, T, P, D)."""
        b, t, p, d = x.shape
        xt = x.transpose(1, 2).reshape(b * p, t, d)
        xt = xt + self.attn_t(self.norm_t(xt))[0]
        x = xt.view(b, p, t, d).transpose(1, 2).reshape(b * t, p, d)
        x = x + self.attn_s(self.norm_s(x))[0]
        x = x + self.mlp(self.norm_m(x))
        return x.view(b, t, p, d)


class _Backbone(nn.Module):
    """Position codes, factorised blocks and the action head shared by decoder and teacher."""

    def __init__(self, config: WorldVLNConfig) -> None:
        super().__init__()
        self.config = config
        d = config.decoder_width
        rows, cols = config.decoder_grid
        pos = sincos_1d(config.segment_len + 1, d)[:, None] + sincos_2d(rows, cols, d)[None]
        self.register_buffer("position", pos, persistent=False)
        self.blocks = nn.ModuleList(
            FactorisedBlock(d, config.decoder_heads, config.dropout) for _ in range(config.decoder_layers)
        )
        self.norm = nn.LayerNorm(d)
        out = config.action_dim * (config.n_bins if config.action_head == "categorical" else 1)
        self.head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, out))

    def features(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, K + 1, P, D) embedding tokens -> (B, K, D) per-waypoint features."""
        x = tokens + self.position
        for block in self.blocks:
            x = block(x)
        return self.norm(x[:, 1:].mean(2))

    def head_output(self, features: torch.Tensor) -> torch.Tensor:
        """(B, K, D) -> (B, K, A, n_bins) logits or (B, K, A) means."""
        out = self.head(features)
        if self.config.action_head == "categorical":
            return out.view(*features.shape[:2], self.config.action_dim, self.config.n_bins)
        return out

    def action_loss(self, output: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """L_act for expert ``actions`` (B, K, A) in [-1, 1]: HL-Gauss cross-entropy (nats per action
        value) for bins, mean absolute error for the Gaussian-mean head."""
        if self.config.action_head == "categorical":
            target = hl_gauss_targets(actions, self.config.n_bins, self.config.hl_gauss_sigma)
            return -(target * output.log_softmax(-1)).sum(-1).mean()
        return (output - actions).abs().mean()

    def deterministic_action(self, output: torch.Tensor) -> torch.Tensor:
        """(B, K, A) action: expected bin centre, or the mean (clamped to [-1, 1])."""
        if self.config.action_head == "categorical":
            return expected_action(output)
        return output.clamp(-1, 1)


class ActionDecoder(_Backbone):
    """Decodes a segment's latent into K x A actions.

    Input: the last observed latent frame (the frames just before the segment) and the segment's
    (predicted or real) latent clip, both (B, t, C, h, w), and with ``config.decoder_world_state`` the
    world model's hidden state at the prediction (B, wm_width), added to every token. Its projection
    starts at zero, so a decoder initialised from the teacher computes the teacher's function at first.
    """

    def __init__(self, config: WorldVLNConfig) -> None:
        super().__init__(config)
        d, r, p = config.decoder_width, config.temporal_downsample, config.decoder_patch
        self.embed_conv = nn.Sequential(nn.Conv2d(config.latent_dim, d, 3, padding=1), nn.GELU())
        self.upsample = nn.Conv2d(d, d * r, 1)  # one latent frame -> r frame feature maps
        self.project = nn.Conv2d(d, d, p, stride=p)
        self.world_state_in = nn.Linear(config.wm_width, d) if config.decoder_world_state else None
        if self.world_state_in is not None:
            nn.init.zeros_(self.world_state_in.weight)
            nn.init.zeros_(self.world_state_in.bias)

    def embed(self, context_latent: torch.Tensor, clip_latent: torch.Tensor) -> torch.Tensor:
        """Vision embedding: (B, 1, C, h, w) and (B, T_lat, C, h, w) -> (B, K + 1, P, D) tokens."""
        latent = torch.cat([context_latent[:, -1:], clip_latent], 1)
        b, t = latent.shape[:2]
        d, r = self.config.decoder_width, self.config.temporal_downsample
        x = self.upsample(self.embed_conv(latent.flatten(0, 1)))
        x = x.view(b * t, r, d, *x.shape[2:]).flatten(0, 1)
        x = self.project(x)  # (B * t * r, D, rows, cols)
        x = x.view(b, t * r, d, -1).transpose(2, 3)
        return x[:, -(self.config.segment_len + 1) :]

    def forward(
        self, context_latent: torch.Tensor, clip_latent: torch.Tensor, world_state: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, K, A, n_bins) logits (categorical head) or (B, K, A) means (Gaussian head).

        :param world_state: (B, wm_width), required when ``config.decoder_world_state``.
        """
        tokens = self.embed(context_latent, clip_latent)
        if self.world_state_in is not None:
            if world_state is None:
                raise ValueError("this decoder reads the world model's state (decoder_world_state=True); pass it")
            tokens = tokens + self.world_state_in(world_state)[:, None, None]
        return self.head_output(self.features(tokens))

    def load_teacher_backbone(self, teacher: VideoActionTeacher) -> None:
        """Initialise the blocks, norm and head from a trained teacher of the same config."""
        for name in ("blocks", "norm", "head"):
            getattr(self, name).load_state_dict(getattr(teacher, name).state_dict())


class VideoActionTeacher(_Backbone):
    """Video-to-action teacher on raw frames (TSformer-VO style divided space-time attention).

    Input: (B, K + 1, H, W, 3) uint8 frames, the frame before the segment then the K segment frames.
    """

    def __init__(self, config: WorldVLNConfig) -> None:
        super().__init__(config)
        patch = config.decoder_patch * config.spatial_downsample
        self.patch_embed = nn.Conv2d(3, config.decoder_width, patch, stride=patch)

    def embed(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, K + 1, H, W, 3) uint8 -> (B, K + 1, P, D) patch tokens."""
        k1 = self.config.segment_len + 1
        if frames.dim() != 5 or frames.shape[1] != k1 or frames.shape[-1] != 3:
            raise ValueError(f"teacher frames must be (B, {k1}, H, W, 3), got {tuple(frames.shape)}")
        b = frames.shape[0]
        x = frames.permute(0, 1, 4, 2, 3).flatten(0, 1).float() / 127.5 - 1
        x = self.patch_embed(x)
        return x.view(b, k1, x.shape[1], -1).transpose(2, 3)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, K, A, n_bins) logits or (B, K, A) means."""
        return self.head_output(self.features(self.embed(frames)))


def alignment_loss(decoder_tokens: torch.Tensor, teacher_tokens: torch.Tensor) -> torch.Tensor:
    """Mean squared error between the decoder's embedding tokens and the (detached) teacher's,
    both (B, K + 1, P, D)."""
    return F.mse_loss(decoder_tokens, teacher_tokens.detach())
