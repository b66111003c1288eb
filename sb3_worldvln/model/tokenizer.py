"""Causal video tokenizer: conv encoder, multi-scale residual quantisation, decoder.

Layout of a video of T = 1 + n * r frames (r = ``temporal_downsample``), causal video VAE style: the
first frame is its own latent frame, then every group of r frames becomes one latent frame, so a
latent frame never depends on later frames. A K = 8 frame segment is K / r = 2 latent frames.

Each latent frame (C, h, w) is quantised coarse to fine, VAR / Infinity style: at scale s the
residual ``z - f_hat`` is area-downsampled to the scale's grid, each cell is replaced by its nearest
code, and the code map is upsampled (bilinear) back to (h, w) and added to ``f_hat``. Tokens of scale s
are ``(B, T_lat, rows_s, cols_s)`` int64 code ids; ``embed`` sums their upsampled code vectors.

While the tokenizer trains, codes that stop winning assignments are restarted on residual vectors of
the batch's finest scale (``dead_code_threshold``): codes only move when chosen, so without restarts
most of the codebook never left its random initialisation and the latents used a handful of codes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
import torch.nn.functional as F
from torch import nn

from sb3_worldvln.model.config import WorldVLNConfig


@dataclass
class QuantizerOutput:
    """:param tokens: per scale (N, rows_s, cols_s) int64.
    :param latent: (N, C, h, w) quantised latent, straight-through (gradients flow to the encoder).
    :param commitment_loss: scalar, beta * ||z - sg(f_hat)||^2.
    :param codebook_loss: scalar, ||sg(z) - f_hat||^2 (moves the codes; plain, not EMA).
    """

    tokens: list[torch.Tensor]
    latent: torch.Tensor
    commitment_loss: torch.Tensor
    codebook_loss: torch.Tensor


class RankSync(Protocol):
    """The collectives of a data-parallel run that the dead-code restarts need
    (:class:`sb3_worldvln.distributed.TensorSync`)."""

    def sum_(self, tensor: torch.Tensor) -> None:
        """``tensor`` summed over ranks, in place."""

    def broadcast_(self, tensor: torch.Tensor) -> None:
        """Rank 0's ``tensor`` on every rank, in place."""


class MultiScaleQuantizer(nn.Module):
    """Residual quantiser over ``config.scale_grids`` with shared or per-scale codebooks."""

    # Code usage is a moving average over about 1 / (1 - USAGE_DECAY) = 100 training steps. Dead codes
    # are looked for every RESTART_EVERY steps; a restarted code starts again at the uniform share, so
    # it has a couple of hundred steps to win assignments before it can count as dead again. By default
    # (``dead_code_pool="finest"``) a dead code restarts on a residual of the finest scale that uses its
    # codebook, never of a coarser one: coarse residuals hold the bulk of the latent (norm about 20
    # against 1 at the finest scale of `small`), so a code restarted on one takes over its scale at once
    # and shifts every finer residual. In a 64x64 run one such restart began a collapse of the whole
    # tokenizer (reconstruction back to the mean colour, codebook loss up 1,000-fold) within 15 steps.
    USAGE_DECAY = 0.99
    RESTART_EVERY = 25

    def __init__(self, config: WorldVLNConfig) -> None:
        super().__init__()
        self.grids = config.scale_grids
        self.latent_size = (config.latent_height, config.latent_width)
        self.beta = config.commitment_weight
        self.dead_code_threshold = config.dead_code_threshold
        self.dead_code_pool = config.dead_code_pool
        n_books = 1 if config.codebook == "shared" else len(self.grids)
        self.codebooks = nn.Parameter(torch.randn(n_books, config.codebook_size, config.latent_dim) * 0.5)
        # Training statistics only, not saved: zips and checkpoints keep their keys. After a resume the
        # bias-corrected average is estimated again from the steps since.
        self.register_buffer("usage", torch.zeros(n_books, config.codebook_size), persistent=False)
        self.register_buffer("usage_updates", torch.zeros((), dtype=torch.long), persistent=False)
        # Set while a data-parallel run trains the tokenizer: the code counts of every rank's batch update
        # the usage (so every rank finds the same dead codes), and rank 0's restarted codebooks replace
        # the others' (restarts draw rank-local residuals). None: this process alone.
        self.rank_sync: RankSync | None = None

    @property
    def num_scales(self) -> int:
        return len(self.grids)

    def book_index(self, scale: int) -> int:
        """Index into ``codebooks`` of the codebook used at ``scale``."""
        return min(scale, self.codebooks.shape[0] - 1)

    def codebook(self, scale: int) -> torch.Tensor:
        """(V, C) code vectors used at ``scale``."""
        return self.codebooks[self.book_index(scale)]

    def upsample(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, rows, cols) -> (N, C, h, w); identity at full size."""
        if x.shape[-2:] == self.latent_size:
            return x
        return F.interpolate(x, size=self.latent_size, mode="bilinear", align_corners=False)

    def downsample(self, x: torch.Tensor, scale: int) -> torch.Tensor:
        """(N, C, h, w) -> (N, C, rows_s, cols_s) by area averaging."""
        grid = self.grids[scale]
        return x if x.shape[-2:] == grid else F.adaptive_avg_pool2d(x, grid)

    def lookup(self, scale: int, ids: torch.Tensor) -> torch.Tensor:
        """Code vectors of ``ids`` (N, rows, cols) int64 -> (N, C, rows, cols)."""
        return self.codebook(scale)[ids].permute(0, 3, 1, 2)

    def soft_lookup(self, scale: int, probs: torch.Tensor) -> torch.Tensor:
        """Expected code vectors under ``probs`` (N, rows, cols, V) -> (N, C, rows, cols)."""
        return (probs @ self.codebook(scale)).permute(0, 3, 1, 2)

    def quantize(self, z: torch.Tensor, num_scales: int | None = None) -> QuantizerOutput:
        """Quantise ``z`` (N, C, h, w) with the first ``num_scales`` scales (default all)."""
        num_scales = self.num_scales if num_scales is None else num_scales
        f_hat = torch.zeros_like(z)
        tokens, residuals = [], []
        for s in range(num_scales):
            residual = self.downsample(z.detach() - f_hat.detach(), s)
            n, c, rows, cols = residual.shape
            flat = residual.permute(0, 2, 3, 1).reshape(-1, c)
            book = self.codebook(s)
            dist = flat.pow(2).sum(1, keepdim=True) - 2 * flat @ book.t() + book.pow(2).sum(1)[None]
            ids = dist.argmin(1).view(n, rows, cols)
            tokens.append(ids)
            residuals.append(flat)
            f_hat = f_hat + self.upsample(self.lookup(s, ids))
        commitment = self.beta * F.mse_loss(z, f_hat.detach())
        codebook_loss = F.mse_loss(f_hat, z.detach())
        if self.training and self.codebooks.requires_grad and self.dead_code_threshold > 0:
            self._track_usage(tokens, residuals)
        return QuantizerOutput(tokens, z + (f_hat - z).detach(), commitment, codebook_loss)

    @torch.no_grad()
    def _track_usage(self, tokens: list[torch.Tensor], residuals: list[torch.Tensor]) -> None:
        """Update the usage averages with this batch's assignments and, every ``RESTART_EVERY`` steps,
        move dead codes onto residual vectors the batch quantised with their codebook at its finest
        scale (so a restarted code starts where real inputs are, not at its random initialisation).

        :param tokens: per scale (N, rows_s, cols_s) ids, as :meth:`quantize` assigned them.
        :param residuals: per scale (N * rows_s * cols_s, C), the vectors those ids quantised.
        """
        n_books, size = self.usage.shape
        counts = torch.zeros_like(self.usage)
        pools: list[list[torch.Tensor]] = [[] for _ in range(n_books)]
        for s, (ids, flat) in enumerate(zip(tokens, residuals)):
            b = self.book_index(s)
            counts[b] += torch.bincount(ids.flatten(), minlength=size).to(counts.dtype)
            if self.dead_code_pool == "finest":
                pools[b] = [flat]  # scales go coarse to fine: the one kept last is the finest
            else:
                pools[b].append(flat)
        if self.rank_sync is not None:
            self.rank_sync.sum_(counts)
        used = counts.sum(1, keepdim=True) > 0
        share = counts / counts.sum(1, keepdim=True).clamp_min(1)
        decay = self.USAGE_DECAY
        self.usage.copy_(torch.where(used, decay * self.usage + (1 - decay) * share, self.usage))
        self.usage_updates += 1
        if int(self.usage_updates) % self.RESTART_EVERY:
            return
        debias = 1 - decay ** int(self.usage_updates)
        dead = self.usage / debias < self.dead_code_threshold / size
        for b in range(n_books):
            codes = dead[b].nonzero().squeeze(1)
            if not pools[b] or not len(codes):
                continue
            pool = torch.cat(pools[b])
            self.codebooks[b, codes] = pool[torch.randint(len(pool), (len(codes),), device=pool.device)]
            self.usage[b, codes] = debias / size
        if self.rank_sync is not None:
            self.rank_sync.broadcast_(self.codebooks.data)

    def embed(self, tokens: list[torch.Tensor]) -> torch.Tensor:
        """Sum of the upsampled code vectors of the given scales (a prefix of all scales is allowed).

        :param tokens: per scale (N, rows_s, cols_s) int64.
        :return: (N, C, h, w).
        """
        f_hat = 0
        for s, ids in enumerate(tokens):
            f_hat = f_hat + self.upsample(self.lookup(s, ids))
        return f_hat

    def scale_inputs(self, tokens: list[torch.Tensor]) -> list[torch.Tensor]:
        """Teacher-forcing inputs of next-scale prediction: for s >= 1, f_hat of scales < s
        downsampled to scale s's grid, (N, C, rows_s, cols_s). Scale 0 has no input (start token).
        """
        inputs = []
        f_hat = 0
        for s in range(1, len(tokens)):
            f_hat = f_hat + self.upsample(self.lookup(s - 1, tokens[s - 1]))
            inputs.append(self.downsample(f_hat, s))
        return inputs


# The config fields a tokenizer's weights and tokens depend on. Two configs equal on these can share one
# tokenizer (``VideoTokenizer.load_state_dict`` alone would accept some that differ, e.g. other scales
# with a shared codebook, and then produce tokens of another grid). The quantiser's training-only
# fields (commitment weight, dead-code threshold) are left out: they do not change a frozen tokenizer.
TOKENIZER_FIELDS = ("height", "width", "spatial_downsample", "temporal_downsample", "tokenizer_channels",
                    "latent_dim", "codebook", "codebook_size", "scales")


def tokenizer_differences(a: WorldVLNConfig, b: WorldVLNConfig) -> dict[str, tuple]:
    """``{field: (a's value, b's value)}`` for the :data:`TOKENIZER_FIELDS` on which ``a`` and ``b``
    differ; empty if a tokenizer of one fits the other."""
    return {name: (getattr(a, name), getattr(b, name)) for name in TOKENIZER_FIELDS
            if getattr(a, name) != getattr(b, name)}


def _stage_channels(config: WorldVLNConfig) -> list[int]:
    stages = config.spatial_downsample.bit_length() - 1
    return [config.tokenizer_channels * min(2**i, 4) for i in range(stages)]


class VideoTokenizer(nn.Module):
    """Causal conv video encoder, multi-scale residual quantiser and decoder.

    Frames are uint8 (B, T, H, W, 3) with T = 1 + n * temporal_downsample; latents are
    (B, 1 + n, C, h, w) float; tokens are a list over scales of (B, 1 + n, rows_s, cols_s) int64.
    """

    def __init__(self, config: WorldVLNConfig) -> None:
        super().__init__()
        self.config = config
        self.r = config.temporal_downsample
        chans = _stage_channels(config)
        layers: list[nn.Module] = []
        c_in = 3
        for c in chans:
            layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), nn.GroupNorm(1, c), nn.SiLU()]
            c_in = c
        layers += [nn.Conv2d(c_in, c_in, 3, padding=1), nn.SiLU()]
        self.frame_encoder = nn.Sequential(*layers)
        # Temporal merge: r frames' features -> one latent frame; the first frame is repeated r times
        # (the causal VAE's replicate padding), so every latent frame goes through the same weights.
        self.temporal_merge = nn.Conv2d(c_in * self.r, config.latent_dim, 1)
        self.temporal_split = nn.Conv2d(config.latent_dim, c_in * self.r, 1)
        layers = [nn.Conv2d(c_in, c_in, 3, padding=1), nn.SiLU()]
        for c in reversed(chans[:-1]):
            layers += [nn.ConvTranspose2d(c_in, c, 4, stride=2, padding=1), nn.GroupNorm(1, c), nn.SiLU()]
            c_in = c
        layers += [nn.ConvTranspose2d(c_in, 3, 4, stride=2, padding=1)]
        self.frame_decoder = nn.Sequential(*layers)
        self.quantizer = MultiScaleQuantizer(config)

    @staticmethod
    def frames_to_float(frames: torch.Tensor) -> torch.Tensor:
        """(B, T, H, W, 3) uint8 or float in [0, 255] -> (B, T, 3, H, W) float in [0, 1]."""
        if frames.dim() != 5 or frames.shape[-1] != 3:
            raise ValueError(f"frames must be (B, T, H, W, 3), got shape {tuple(frames.shape)}")
        return frames.permute(0, 1, 4, 2, 3).float() / 255.0

    def latent_frames(self, num_frames: int) -> int:
        """Latent frames of a video of ``num_frames`` frames (1 + n * r)."""
        if num_frames < 1 or (num_frames - 1) % self.r:
            raise ValueError(
                f"a video of {num_frames} frames cannot be tokenized: need 1 + n * {self.r} frames "
                f"(the first frame alone, then groups of temporal_downsample={self.r}); pad the clip by "
                "repeating its last frame"
            )
        return 1 + (num_frames - 1) // self.r

    def encode_continuous(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, H, W) float in [0, 1] -> (B, 1 + n, C, h, w) continuous latent."""
        b, t = x.shape[:2]
        n_lat = self.latent_frames(t)
        feats = self.frame_encoder(x.flatten(0, 1) * 2 - 1)
        feats = feats.reshape(b, t, *feats.shape[1:])
        first = feats[:, :1].expand(b, self.r, *feats.shape[2:])
        groups = torch.cat([first, feats[:, 1:]], dim=1)  # (B, n_lat * r, c, h, w)
        groups = groups.reshape(b * n_lat, self.r * feats.shape[2], *feats.shape[3:])
        return self.temporal_merge(groups).view(b, n_lat, -1, *feats.shape[3:])

    def quantize(self, z: torch.Tensor, num_scales: int | None = None) -> QuantizerOutput:
        """Quantise a (B, T_lat, C, h, w) latent; tokens come back as (B, T_lat, rows, cols)."""
        b, t = z.shape[:2]
        out = self.quantizer.quantize(z.flatten(0, 1), num_scales)
        out.tokens = [ids.view(b, t, *ids.shape[1:]) for ids in out.tokens]
        out.latent = out.latent.view(z.shape)
        return out

    @torch.no_grad()
    def encode(self, frames: torch.Tensor, num_scales: int | None = None) -> list[torch.Tensor]:
        """Token ids of ``frames`` (B, T, H, W, 3) uint8: a list over scales of (B, T_lat, rows, cols)."""
        return self.quantize(self.encode_continuous(self.frames_to_float(frames)), num_scales).tokens

    def embed(self, tokens: list[torch.Tensor]) -> torch.Tensor:
        """Latent (B, T_lat, C, h, w) of tokens (a list over scales, a prefix of scales allowed)."""
        b, t = tokens[0].shape[:2]
        latent = self.quantizer.embed([ids.flatten(0, 1) for ids in tokens])
        return latent.view(b, t, *latent.shape[1:])

    def decode(self, latent: torch.Tensor, first_frame: bool = True) -> torch.Tensor:
        """Frames of a latent (B, T_lat, C, h, w) -> (B, T, 3, H, W) float in [0, 1].

        :param first_frame: latent frame 0 is a first frame (decodes to 1 frame, T = 1 + (T_lat - 1) r);
            False for a clip that continues a video (T = T_lat * r).
        """
        b, t = latent.shape[:2]
        feats = self.temporal_split(latent.flatten(0, 1))
        c = feats.shape[1] // self.r
        feats = feats.reshape(b, t * self.r, c, *feats.shape[2:])
        if first_frame:
            feats = torch.cat([feats[:, :1], feats[:, self.r:]], dim=1)
        frames = self.frame_decoder(feats.flatten(0, 1))
        return torch.sigmoid(frames).reshape(b, feats.shape[1], *frames.shape[1:])

    def reconstruct(self, x: torch.Tensor, num_scales: int | None = None) -> tuple[torch.Tensor, QuantizerOutput]:
        """Encode, quantise (the first ``num_scales`` scales, default all) and decode a video
        (B, T, 3, H, W) float in [0, 1]: the reconstruction (same shape, in [0, 1]) and the quantiser's
        output (tokens, latent and its losses)."""
        q = self.quantize(self.encode_continuous(x), num_scales)
        return self.decode(q.latent), q

    def losses(self, frames: torch.Tensor) -> dict[str, torch.Tensor]:
        """Training losses on a batch of videos (B, T, H, W, 3) uint8: reconstruction (MSE in [0, 1]),
        commitment and codebook; ``loss`` is their sum."""
        x = self.frames_to_float(frames)
        reconstruction, q = self.reconstruct(x)
        recon = F.mse_loss(reconstruction, x)
        return {
            "loss": recon + q.commitment_loss + q.codebook_loss,
            "reconstruction": recon,
            "commitment": q.commitment_loss,
            "codebook": q.codebook_loss,
        }
