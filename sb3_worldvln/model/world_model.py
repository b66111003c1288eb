"""Latent autoregressive world model: clip-order autoregression, next-scale prediction inside a clip.

Sequence layout (every part is a block of tokens, its attention is set by an explicit mask):

``[prefix | summary(clip 0) | pred(clip 1, scale 0) ... pred(clip 1, scale S-1) | summary(clip 1) | ...]``

* prefix: a start token, the state vector (one token, if ``state_dim > 0``) and the instruction tokens;
  bidirectional among themselves, padding masked.
* pred(c, s): the input of scale s of clip c, VAR style: a start token at s = 0, else the sum of the
  clip's code vectors of scales < s downsampled to scale s's grid. Its outputs are the logits of the
  scale-s tokens. It sees the prefix, the summaries of clips < c and pred(c, s') for s' <= s.
* summary(c): the full quantised latent of clip c at the finest grid; it carries clip c to later
  clips (which never see clip c's pred blocks). It sees the prefix and summaries of clips <= c.
  Clip 0 is the first frame: a summary only, never predicted. With ``config.frame_stem_downsample``
  the summary also holds tokens of clip c's newest raw frame from a trainable convolution
  (:class:`FrameStem`): a 16x tokenizer keeps a median fifth of a small object's pixels (docs/training.md,
  "What caps the visual classes"), and a summary is never a target, so it can carry more than the
  tokens do without leaking anything the model has to predict.

So logits of clip c depend only on the instruction, state and clips < c (causality), and at
inference the observed clips enter as summaries once, in one cached pass; the target clip is then
sampled scale by scale, each step attending to the cache.

Full-sequence variant (``config.full_sequence``, the paper's ablation): pred(c, s) sees the prefix,
the first frame's summary and pred(c, s' <= s) only, so every clip is predicted from the instruction,
state and first frame, never from real observations after the first frame (non-autoregressive over
clips; the clip-position embedding says which clip it is).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from sb3_worldvln.model.config import WorldVLNConfig
from sb3_worldvln.model.layers import Block, sincos_2d
from sb3_worldvln.model.tokenizer import MultiScaleQuantizer

PREFIX, PRED, SUMMARY = 0, 1, 2
LATENT_MODES = ("sample", "argmax", "expected")


@dataclass
class _Meta:
    """Per-token block labels (N,) int64: clip index (-1 for the prefix), kind, scale."""

    clip: torch.Tensor
    kind: torch.Tensor
    scale: torch.Tensor

    @staticmethod
    def cat(parts: list[_Meta]) -> _Meta:
        return _Meta(*(torch.cat([getattr(p, f) for p in parts]) for f in ("clip", "kind", "scale")))


@dataclass
class WorldModelCache:
    """Keys/values of the context (prefix and observed clips) and of the scales decoded so far.

    :param kv: per layer (keys, values), each (B, heads, M, D / heads).
    :param meta: block labels of the M cached positions.
    :param key_valid: (B, M) bool, False for instruction padding.
    :param features: (B, wm_width) mean of the final hidden states over the valid context tokens,
        a summary of the observation for value heads.
    :param target_clip: index of the clip to predict next.
    """

    kv: list[tuple[torch.Tensor, torch.Tensor]]
    meta: _Meta
    key_valid: torch.Tensor
    features: torch.Tensor
    target_clip: int


@dataclass
class ClipPrediction:
    """A predicted clip.

    :param latent: (B, T_lat, C, h, w) predicted latent (sum of code vectors, or of expected code
        vectors in ``"expected"`` mode, which keeps it differentiable).
    :param tokens: per scale (B, T_lat, rows, cols) int64 (argmax ids in ``"expected"`` mode).
    :param log_prob: (B,) summed log-probability of ``tokens`` under the sampling distribution
        (temperature and top-k applied), or None in ``"expected"`` mode.
    :param logits: per scale (B, T_lat, rows, cols, V) raw logits.
    :param world_state: (B, wm_width) the world model's state at the prediction, which the action
        decoder reads (``config.decoder_world_state``): the pooled context features plus the final
        hidden states of the finest scale's block averaged over its tokens.
    """

    latent: torch.Tensor
    tokens: list[torch.Tensor]
    log_prob: torch.Tensor | None
    logits: list[torch.Tensor]
    world_state: torch.Tensor


@dataclass
class TeacherForced:
    """Output of :meth:`WorldModel.teacher_forced`.

    :param logits: per clip 1.., per scale (B, t_c, rows_s, cols_s, V).
    :param world_state: (B, wm_width) the world state at the last clip, as
        :attr:`ClipPrediction.world_state` defines it (here from ground-truth coarser scales).
    :param context: the cache :meth:`WorldModel.context` builds from the same observed clips (the
        prefix and summary positions of this pass, whose outputs never see a pred block), ready for
        :meth:`WorldModel.predict_clip` of the last clip without a second context pass.
    """

    logits: list[list[torch.Tensor]]
    world_state: torch.Tensor
    context: WorldModelCache


class FrameStem(nn.Module):
    """Tokens of a raw frame for a summary block: stride-2 3x3 convolutions (GELU between) from
    (B, H, W, 3) in [0, 255] down by ``config.frame_stem_downsample`` to (B, rows * cols, wm_width),
    ordered (row, col). Trained with the world model (not frozen like the tokenizer)."""

    def __init__(self, config: WorldVLNConfig) -> None:
        super().__init__()
        d = config.wm_width
        n = config.frame_stem_downsample.bit_length() - 1
        widths = [min(d, 16 << i) for i in range(n - 1)] + [d]
        layers: list[nn.Module] = []
        for c_in, c_out in zip([3, *widths], widths):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GELU()]
        self.net = nn.Sequential(*layers[:-1])
        self.kind = nn.Parameter(torch.randn(d) * 0.02)  # tells these tokens from the latent's

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if frames.dim() != 4 or frames.shape[-1] != 3:
            raise ValueError(f"frames must be (B, H, W, 3), got shape {tuple(frames.shape)}")
        x = self.net(frames.permute(0, 3, 1, 2).float() / 127.5 - 1)
        return x.flatten(2).transpose(1, 2)


class WorldModel(nn.Module):
    """Transformer over [instruction | first-frame pyramid | clip pyramids ...] (see module docstring).

    The quantiser (codebooks) belongs to the frozen :class:`VideoTokenizer` and is passed to the
    methods that turn tokens into inputs, so the world model holds no copy of it.
    """

    def __init__(self, config: WorldVLNConfig) -> None:
        super().__init__()
        self.config = config
        d = config.wm_width
        self.num_scales = len(config.scale_grids)
        self.start = nn.Parameter(torch.randn(d) * 0.02)
        self.sos = nn.Parameter(torch.randn(d) * 0.02)
        self.text_in = nn.Linear(config.text_width, d)
        self.state_in = nn.Linear(config.state_dim, d) if config.state_dim else None
        self.latent_in = nn.Linear(config.latent_dim, d)
        self.scale_embed = nn.Embedding(self.num_scales + 1, d)  # last row: summary blocks
        self.frame_embed = nn.Embedding(max(config.clip_latent_frames, 1), d)
        self.clip_embed = nn.Embedding(config.max_clips, d)
        self.frame_stem = FrameStem(config) if config.frame_stem_downsample else None
        self.blocks = nn.ModuleList(
            Block(d, config.wm_heads, config.dropout) for _ in range(config.wm_layers)
        )
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, config.codebook_size)
        nn.init.normal_(self.head.weight, std=0.02)
        nn.init.zeros_(self.head.bias)

    # ----------------------------------------------------------------------------------------- inputs
    def _prefix(
        self, text: torch.Tensor, text_mask: torch.Tensor, state: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, _Meta]:
        b = text.shape[0]
        parts = [self.start.expand(b, 1, -1)]
        valid = [torch.ones(b, 1, dtype=torch.bool, device=text.device)]
        if self.state_in is not None:
            if state is None:
                raise ValueError(f"this world model expects a state vector of {self.config.state_dim} values")
            parts.append(self.state_in(state.float())[:, None])
            valid.append(valid[0])
        parts.append(self.text_in(text))
        valid.append(text_mask.bool())
        x = torch.cat(parts, 1)
        n = x.shape[1]
        meta = _Meta(*(torch.full((n,), v, dtype=torch.long, device=x.device) for v in (-1, PREFIX, 0)))
        return x, torch.cat(valid, 1), meta

    def _positions(self, clip: int, scale: int, frames: int, rows: int, cols: int, device) -> torch.Tensor:
        """(frames * rows * cols, D) position code of one block, ordered (frame, row, col)."""
        d = self.config.wm_width
        pos = sincos_2d(rows, cols, d, device)[None] + self.frame_embed.weight[:frames, None]
        pos = pos + self.scale_embed.weight[scale] + self.clip_embed.weight[clip]
        return pos.reshape(frames * rows * cols, d)

    def _meta(self, clip: int, kind: int, scale: int, n: int, device) -> _Meta:
        return _Meta(*(torch.full((n,), v, dtype=torch.long, device=device) for v in (clip, kind, scale)))

    def _summary(self, clip: int, latent: torch.Tensor, frame: torch.Tensor | None) -> tuple[torch.Tensor, _Meta]:
        """Tokens of a summary block from a (B, t, C, h, w) latent and, with a frame stem, the clip's
        newest frame (B, H, W, 3) in [0, 255]."""
        b, t, _, h, w = latent.shape
        x = self.latent_in(latent.permute(0, 1, 3, 4, 2).reshape(b, t * h * w, -1))
        x = x + self._positions(clip, self.num_scales, t, h, w, latent.device)
        if self.frame_stem is not None:
            if frame is None:
                raise ValueError(f"this world model reads each observed clip's newest frame "
                                 f"(frame_stem_downsample={self.config.frame_stem_downsample}); pass frames")
            rows, cols = (n // self.config.frame_stem_downsample for n in (self.config.height, self.config.width))
            stem = self.frame_stem(frame) + self.frame_stem.kind + self.clip_embed.weight[clip]
            x = torch.cat([x, stem + sincos_2d(rows, cols, self.config.wm_width, latent.device)], 1)
        return x, self._meta(clip, SUMMARY, self.num_scales, x.shape[1], latent.device)

    def _pred(self, clip: int, scale: int, scale_input: torch.Tensor | None, b: int, t: int, device):
        """Tokens of pred(clip, scale); ``scale_input`` (B, t, C, rows, cols) or None at scale 0."""
        rows, cols = self.config.scale_grids[scale]
        n = t * rows * cols
        if scale_input is None:
            x = self.sos.expand(b, n, -1)
        else:
            x = self.latent_in(scale_input.permute(0, 1, 3, 4, 2).reshape(b, n, -1))
        x = x + self._positions(clip, scale, t, rows, cols, device)
        return x, self._meta(clip, PRED, scale, n, device)

    def _visible(self, q: _Meta, k: _Meta) -> torch.Tensor:
        """(Nq, Nk) bool attention pattern of the block layout (see module docstring)."""
        qc, qk, qs = (x[:, None] for x in (q.clip, q.kind, q.scale))
        kc, kk, ks = (x[None] for x in (k.clip, k.kind, k.scale))
        earlier = (kc == 0) if self.config.full_sequence else (kc < qc)
        pred = (qk == PRED) & (((kk == SUMMARY) & earlier) | ((kk == PRED) & (kc == qc) & (ks <= qs)))
        summary = (qk == SUMMARY) & (kk == SUMMARY) & (kc <= qc)
        return (kk == PREFIX) | pred | summary

    def _run(
        self,
        x: torch.Tensor,
        meta: _Meta,
        valid: torch.Tensor,
        cache: WorldModelCache | None = None,
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]], _Meta, torch.Tensor]:
        """Run the blocks on new tokens ``x`` (B, N, D) after the cached ones; returns normed outputs."""
        keys_meta = meta if cache is None else _Meta.cat([cache.meta, meta])
        keys_valid = valid if cache is None else torch.cat([cache.key_valid, valid], 1)
        mask = self._visible(meta, keys_meta)[None] & keys_valid[:, None, :]
        kv = []
        for i, block in enumerate(self.blocks):
            x, layer_kv = block(x, mask, None if cache is None else cache.kv[i])
            kv.append(layer_kv)
        return self.norm(x), kv, keys_meta, keys_valid

    # --------------------------------------------------------------------------------------- training
    def teacher_forced(
        self,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        state: torch.Tensor | None,
        clips: list[list[torch.Tensor]],
        quantizer: MultiScaleQuantizer,
        frames: list[torch.Tensor] | None = None,
    ) -> TeacherForced:
        """Teacher-forced logits of every clip after the first, in one pass, and the world state at
        the last clip (what the action decoder reads when trained on ground-truth latents).

        :param text: (B, L, text_width) from the :class:`TextEncoder`; ``text_mask`` (B, L) bool.
        :param state: (B, state_dim) or None when ``state_dim == 0``.
        :param clips: ground-truth tokens per clip, per scale (B, t_c, rows_s, cols_s) int64; clip 0 is
            the first frame (t = 1), the others have ``clip_latent_frames`` latent frames.
        :param frames: per observed clip (every clip but the last) its newest frame (B, H, W, 3) in
            [0, 255]; needed with ``config.frame_stem_downsample`` only.
        """
        if not 2 <= len(clips) <= self.config.max_clips:
            raise ValueError(f"need 2 to max_clips={self.config.max_clips} clips, got {len(clips)}")
        x, valid, meta = self._prefix(text, text_mask, state)
        b, device = x.shape[0], x.device
        xs, metas, shapes = [x], [meta], []
        for c, tokens in enumerate(clips):
            t = tokens[0].shape[1]
            flat = [ids.flatten(0, 1) for ids in tokens]
            if c > 0:
                inputs = [None, *quantizer.scale_inputs(flat)]
                for s, inp in enumerate(inputs):
                    inp = None if inp is None else inp.view(b, t, *inp.shape[1:])
                    xb, mb = self._pred(c, s, inp, b, t, device)
                    xs.append(xb)
                    metas.append(mb)
                    shapes.append((c, s, tuple(tokens[s].shape)))
            if c < len(clips) - 1:
                latent = quantizer.embed(flat)
                xb, mb = self._summary(c, latent.view(b, t, *latent.shape[1:]), None if frames is None else frames[c])
                xs.append(xb)
                metas.append(mb)
        x = torch.cat(xs, 1)
        meta = _Meta.cat(metas)
        key_valid = _pad_valid(valid, x.shape[1])
        out, kv, _, _ = self._run(x, meta, key_valid)
        logits = self.head(out[:, meta.kind == PRED])
        result: list[list[torch.Tensor]] = [[] for _ in clips[1:]]
        offset = 0
        for c, _s, shape in shapes:
            n = shape[1] * shape[2] * shape[3]
            result[c - 1].append(logits[:, offset : offset + n].reshape(*shape, -1))
            offset += n
        # The last clip's context is exactly what :meth:`context` caches: the prefix and every summary.
        observed = meta.kind != PRED
        weights = (observed[None] & key_valid).float()[..., None]
        features = (out * weights).sum(1) / weights.sum(1)
        finest = (meta.clip == len(clips) - 1) & (meta.kind == PRED) & (meta.scale == self.num_scales - 1)
        cache = WorldModelCache(
            [(k[:, :, observed], v[:, :, observed]) for k, v in kv],
            _Meta(meta.clip[observed], meta.kind[observed], meta.scale[observed]),
            key_valid[:, observed], features, target_clip=len(clips) - 1,
        )
        return TeacherForced(result, features + out[:, finest].mean(1), cache)

    def forward(
        self,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        state: torch.Tensor | None,
        clips: list[list[torch.Tensor]],
        quantizer: MultiScaleQuantizer,
        frames: list[torch.Tensor] | None = None,
    ) -> list[list[torch.Tensor]]:
        """Teacher-forced logits (see :meth:`teacher_forced`): per clip 1.., per scale
        (B, t_c, rows_s, cols_s, V)."""
        return self.teacher_forced(text, text_mask, state, clips, quantizer, frames).logits

    def loss(
        self,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        state: torch.Tensor | None,
        clips: list[list[torch.Tensor]],
        quantizer: MultiScaleQuantizer,
        frames: list[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """L_wm: mean cross-entropy (nats per token) of the ground-truth tokens of clips 1.."""
        return token_loss(self(text, text_mask, state, clips, quantizer, frames), clips)

    # -------------------------------------------------------------------------------------- inference
    def context(
        self,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        state: torch.Tensor | None,
        latents: list[torch.Tensor],
        frames: list[torch.Tensor] | None = None,
    ) -> WorldModelCache:
        """Encode the prefix and the observed clips' summaries in one pass and cache them.

        :param latents: per observed clip (B, t_c, C, h, w) quantised latent; clip 0 the first frame.
        :param frames: per observed clip its newest frame (B, H, W, 3) in [0, 255] (with a frame stem).
        """
        if not 1 <= len(latents) < self.config.max_clips:
            raise ValueError(f"need 1 to max_clips - 1 = {self.config.max_clips - 1} observed clips")
        x, valid, meta = self._prefix(text, text_mask, state)
        xs, metas = [x], [meta]
        for c, latent in enumerate(latents):
            xb, mb = self._summary(c, latent, None if frames is None else frames[c])
            xs.append(xb)
            metas.append(mb)
        x = torch.cat(xs, 1)
        out, kv, meta, valid = self._run(x, _Meta.cat(metas), _pad_valid(valid, x.shape[1]))
        weights = valid.float()[..., None]
        features = (out * weights).sum(1) / weights.sum(1)
        return WorldModelCache(kv, meta, valid, features, target_clip=len(latents))

    def _step(self, cache: WorldModelCache, x: torch.Tensor, meta: _Meta) -> torch.Tensor:
        """Append a pred block to ``cache`` (in place) and return its final hidden states (B, n, D)."""
        valid = torch.ones(x.shape[0], x.shape[1], dtype=torch.bool, device=x.device)
        out, cache.kv, cache.meta, cache.key_valid = self._run(x, meta, valid, cache)
        return out

    def predict_clip(
        self,
        cache: WorldModelCache,
        quantizer: MultiScaleQuantizer,
        mode: str = "sample",
        tokens: list[torch.Tensor] | None = None,
        generator: torch.Generator | None = None,
    ) -> ClipPrediction:
        """Decode the next clip scale by scale with the KV cache (``cache`` is extended in place).

        :param mode: ``"sample"`` (temperature / top-k from the config), ``"argmax"``, or ``"expected"``
            (each scale's expected code vectors feed the next scale: deterministic and differentiable).
        :param tokens: force these tokens (per scale (B, T_lat, rows, cols)) instead of choosing;
            their log-probability is returned (for re-evaluating a sampled latent).
        """
        if mode not in LATENT_MODES:
            raise ValueError(f"mode={mode!r} is not valid; choose one of {LATENT_MODES}")
        b = cache.key_valid.shape[0]
        t = self.config.clip_latent_frames
        c = cache.target_clip
        h, w = self.config.latent_height, self.config.latent_width
        f_hat = torch.zeros(b * t, self.config.latent_dim, h, w, device=cache.key_valid.device)
        chosen, all_logits, log_prob = [], [], torch.zeros(b, device=f_hat.device)
        for s, (rows, cols) in enumerate(self.config.scale_grids):
            inp = None if s == 0 else quantizer.downsample(f_hat, s).view(b, t, -1, rows, cols)
            x, meta = self._pred(c, s, inp, b, t, f_hat.device)
            hidden = self._step(cache, x, meta)
            logits = self.head(hidden).view(b * t, rows, cols, -1)
            logp = sampling_log_probs(logits, self.config.temperature, self.config.top_k)
            if tokens is not None:
                ids = tokens[s].flatten(0, 1)
            elif mode == "sample":
                ids = torch.multinomial(logp.exp().view(-1, logp.shape[-1]), 1, generator=generator)
                ids = ids.view(b * t, rows, cols)
            else:
                ids = logits.argmax(-1)
            if mode == "expected" and tokens is None:
                code = quantizer.soft_lookup(s, logits.softmax(-1))
            else:
                code = quantizer.lookup(s, ids)
                log_prob = log_prob + logp.gather(-1, ids[..., None]).view(b, -1).sum(1)
            f_hat = f_hat + quantizer.upsample(code)
            chosen.append(ids.view(b, t, rows, cols))
            all_logits.append(logits.view(b, t, rows, cols, -1))
        latent = f_hat.view(b, t, *f_hat.shape[1:])
        log_prob = None if mode == "expected" and tokens is None else log_prob
        return ClipPrediction(latent, chosen, log_prob, all_logits, cache.features + hidden.mean(1))

    def hold_clip(self, cache: WorldModelCache, last_latent: torch.Tensor) -> ClipPrediction:
        """The direct-mapping stand-in for :meth:`predict_clip` (``config.direct_mapping``): no future is
        predicted; the clip is the last observed latent frame held still and the world state is the
        pooled context features alone. Tokens are zeros and the log-probability is None (nothing sampled).

        :param last_latent: (B, 1, C, h, w) newest observed latent frame.
        """
        b, t = last_latent.shape[0], self.config.clip_latent_frames
        tokens = [torch.zeros(b, t, rows, cols, dtype=torch.long, device=last_latent.device)
                  for rows, cols in self.config.scale_grids]
        return ClipPrediction(last_latent.expand(-1, t, -1, -1, -1), tokens, None, [], cache.features)


def token_loss(logits: list[list[torch.Tensor]], clips: list[list[torch.Tensor]],
               scored: torch.Tensor | None = None) -> torch.Tensor:
    """L_wm from teacher-forced ``logits`` (per clip 1.., per scale, (B, t, rows, cols, V)) and the
    ground-truth ``clips``: the mean cross-entropy over the scored tokens.

    :param scored: optional (B, n_clips - 1) bool, which predicted clips of which sample count (all by
        default). Clips left out still condition the later ones; only their own tokens are not targets.
    """
    if scored is None:
        flat_logits = torch.cat([lg.reshape(-1, lg.shape[-1]) for clip in logits for lg in clip])
        targets = torch.cat([ids.reshape(-1) for clip in clips[1:] for ids in clip])
        return F.cross_entropy(flat_logits, targets)
    total = logits[0][0].new_zeros(())
    count = logits[0][0].new_zeros(())
    for c, (clip_logits, clip_ids) in enumerate(zip(logits, clips[1:])):
        weight = scored[:, c].to(total.dtype)
        for lg, ids in zip(clip_logits, clip_ids):
            per_token = F.cross_entropy(lg.reshape(-1, lg.shape[-1]), ids.reshape(-1), reduction="none")
            per_sample = per_token.view(ids.shape[0], -1)
            total = total + (per_sample.sum(1) * weight).sum()
            count = count + per_sample.shape[1] * weight.sum()
    return total / count.clamp(min=1.0)


def sampling_log_probs(logits: torch.Tensor, temperature: float, top_k: int) -> torch.Tensor:
    """Log-probabilities of the distribution tokens are sampled from: logits / temperature, restricted
    to the ``top_k`` largest (0 = all). Tokens outside the top k get -inf.

    :param logits: (..., V). :return: (..., V) log-probabilities.
    """
    logits = logits / temperature
    if 0 < top_k < logits.shape[-1]:
        kth = logits.topk(top_k, dim=-1).values[..., -1:]
        logits = logits.masked_fill(logits < kth, float("-inf"))
    return logits.log_softmax(-1)


def _pad_valid(prefix_valid: torch.Tensor, n: int) -> torch.Tensor:
    """(B, N) key validity: the prefix's own, then ``n - N_prefix`` always-valid clip tokens."""
    rest = torch.ones(prefix_valid.shape[0], n - prefix_valid.shape[1], dtype=torch.bool,
                      device=prefix_valid.device)
    return torch.cat([prefix_valid, rest], 1)
