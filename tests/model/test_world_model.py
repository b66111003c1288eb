import pytest
import torch
import torch.nn.functional as F

from sb3_worldvln.model.config import make_config
from sb3_worldvln.model.tokenizer import MultiScaleQuantizer
from sb3_worldvln.model.world_model import WorldModel, sampling_log_probs, token_loss


def _setup(**kw):
    torch.manual_seed(0)
    config = make_config("tiny", **{**dict(height=32, width=32, instruction_len=6, wm_layers=2), **kw})
    return config, WorldModel(config).eval(), MultiScaleQuantizer(config)


def _inputs(config, b=2, n_clips=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    text = torch.randn(b, config.instruction_len, config.text_width, generator=g)
    mask = torch.ones(b, config.instruction_len, dtype=torch.bool)
    mask[:, 4:] = False
    state = torch.randn(b, config.state_dim, generator=g)
    clips = []
    for c in range(n_clips):
        t = 1 if c == 0 else config.clip_latent_frames
        v = config.codebook_size
        clips.append([torch.randint(0, v, (b, t, r, k), generator=g) for r, k in config.scale_grids])
    return text, mask, state, clips


def _frames(config, n, b=2, seed=0):
    """The newest raw frame (B, H, W, 3) in [0, 255] of each of ``n`` observed clips."""
    g = torch.Generator().manual_seed(seed)
    return [torch.randint(0, 256, (b, config.height, config.width, 3), generator=g).float() for _ in range(n)]


def _latent(quantizer, tokens):
    b, t = tokens[0].shape[:2]
    latent = quantizer.embed([ids.flatten(0, 1) for ids in tokens])
    return latent.view(b, t, *latent.shape[1:])


@pytest.mark.parametrize("kw", [dict(), dict(segment_len=8, context_frames=8, codebook="per_scale"),
                                dict(height=16, width=24, state_dim=0, decoder_patch=1)])
def test_logit_shapes_for_any_config(kw):
    config, wm, quantizer = _setup(**kw)
    text, mask, state, clips = _inputs(config)
    logits = wm(text, mask, state if config.state_dim else None, clips, quantizer)
    assert len(logits) == 2
    for clip_logits, clip in zip(logits, clips[1:]):
        assert [lg.shape for lg in clip_logits] == [(*ids.shape, config.codebook_size) for ids in clip]
    loss = wm.loss(text, mask, state if config.state_dim else None, clips, quantizer)
    assert loss.ndim == 0 and torch.isfinite(loss)


def test_later_clips_never_change_earlier_logits():
    config, wm, quantizer = _setup()
    text, mask, state, clips = _inputs(config, n_clips=4)
    base = wm(text, mask, state, clips, quantizer)
    changed = [list(c) for c in clips]
    changed[2] = [(ids + 1) % config.codebook_size for ids in changed[2]]
    out = wm(text, mask, state, changed, quantizer)
    for s in range(len(config.scales)):
        torch.testing.assert_close(out[0][s], base[0][s], rtol=0, atol=0)  # clip 1 untouched
    assert not torch.allclose(out[2][0], base[2][0])  # clip 3 conditions on clip 2


def test_finer_scales_never_change_coarser_logits_of_the_same_clip():
    config, wm, quantizer = _setup()
    text, mask, state, clips = _inputs(config)
    base = wm(text, mask, state, clips, quantizer)
    changed = [list(c) for c in clips]
    changed[1][1] = (changed[1][1] + 1) % config.codebook_size  # scale 1 of clip 1
    out = wm(text, mask, state, changed, quantizer)
    torch.testing.assert_close(out[0][0], base[0][0], rtol=0, atol=0)
    torch.testing.assert_close(out[0][1], base[0][1], rtol=0, atol=0)  # scale 1's input is scales < 1
    assert not torch.allclose(out[0][2], base[0][2])


def test_padding_tokens_are_ignored():
    config, wm, quantizer = _setup()
    text, mask, state, clips = _inputs(config)
    base = wm(text, mask, state, clips, quantizer)
    text2 = text.clone()
    text2[:, 4:] = 100.0  # padding positions
    out = wm(text2, mask, state, clips, quantizer)
    torch.testing.assert_close(out[1][2], base[1][2], rtol=0, atol=1e-6)


def test_full_sequence_ignores_real_observations_after_the_first_frame():
    config, wm, quantizer = _setup(full_sequence=True)
    text, mask, state, clips = _inputs(config)
    base = wm(text, mask, state, clips, quantizer)
    changed = [list(c) for c in clips]
    changed[1] = [(ids + 3) % config.codebook_size for ids in changed[1]]
    out = wm(text, mask, state, changed, quantizer)
    torch.testing.assert_close(out[1][0], base[1][0], rtol=0, atol=0)  # clip 2 does not see clip 1
    changed[0] = [(ids + 3) % config.codebook_size for ids in changed[0]]
    assert not torch.allclose(wm(text, mask, state, changed, quantizer)[1][0], base[1][0])


@pytest.mark.parametrize("kw", [dict(full_sequence=False), dict(full_sequence=True), dict(frame_stem_downsample=8)])
def test_kv_cache_decoding_equals_full_recompute(kw):
    config, wm, quantizer = _setup(**kw, temperature=0.7, top_k=10)
    text, mask, state, clips = _inputs(config)
    frames = _frames(config, 2)  # ignored without a frame stem
    cache = wm.context(text, mask, state, [_latent(quantizer, c) for c in clips[:2]], frames)
    pred = wm.predict_clip(cache, quantizer, mode="sample", generator=torch.Generator().manual_seed(1))
    full = wm(text, mask, state, [clips[0], clips[1], pred.tokens], quantizer, frames)[1]
    for s in range(len(config.scales)):
        torch.testing.assert_close(pred.logits[s], full[s], rtol=0, atol=1e-5)
    # The sampled tokens' log-probability, recomputed teacher-forced, is the one reported.
    logp = sum(sampling_log_probs(full[s], 0.7, 10).gather(-1, pred.tokens[s][..., None]).sum((1, 2, 3, 4))
               for s in range(len(config.scales)))
    torch.testing.assert_close(pred.log_prob, logp, rtol=0, atol=1e-4)
    torch.testing.assert_close(pred.latent, _latent(quantizer, pred.tokens), rtol=0, atol=1e-6)
    # Forcing the same tokens gives the same log-probability (re-evaluation of a sampled latent).
    cache = wm.context(text, mask, state, [_latent(quantizer, c) for c in clips[:2]], frames)
    forced = wm.predict_clip(cache, quantizer, tokens=pred.tokens)
    torch.testing.assert_close(forced.log_prob, pred.log_prob, rtol=0, atol=1e-5)
    # The teacher-forced world state is the one the cached decoder computes from the same tokens.
    teacher = wm.teacher_forced(text, mask, state, [clips[0], clips[1], pred.tokens], quantizer, frames)
    torch.testing.assert_close(teacher.world_state, forced.world_state, rtol=0, atol=1e-5)
    # Its context cache is the one context() builds: decoding from it gives the same clip.
    again = wm.predict_clip(teacher.context, quantizer, tokens=pred.tokens)
    torch.testing.assert_close(again.log_prob, pred.log_prob, rtol=0, atol=1e-4)
    torch.testing.assert_close(again.world_state, forced.world_state, rtol=0, atol=1e-5)


def test_frame_stem_frames_condition_only_the_clips_after_theirs():
    config, wm, quantizer = _setup(frame_stem_downsample=8)
    text, mask, state, clips = _inputs(config, n_clips=4)
    frames = _frames(config, 3)
    base = wm(text, mask, state, clips, quantizer, frames)
    changed = [f.clone() for f in frames]
    changed[2] = 255 - changed[2]  # the newest frame of clip 2
    out = wm(text, mask, state, clips, quantizer, changed)
    for c in (0, 1):  # clips 1 and 2: predicted before clip 2 is observed
        for s in range(len(config.scales)):
            torch.testing.assert_close(out[c][s], base[c][s], rtol=0, atol=0)
    assert not torch.allclose(out[2][0], base[2][0])  # clip 3 sees clip 2's frame
    changed[0] = 255 - changed[0]
    assert not torch.allclose(wm(text, mask, state, clips, quantizer, changed)[0][0], base[0][0])
    with pytest.raises(ValueError, match="frame_stem_downsample=8.*pass frames"):
        wm(text, mask, state, clips, quantizer)


@pytest.mark.parametrize("stem", [8, 0])
def test_frame_stem_learns_what_only_the_frame_shows(stem):
    """Every sample has the same instruction, state and first-clip tokens; only its raw frame (bright
    or dark) tells which token its next clip starts with. With the frame stem the scale-0 loss falls
    far below ln 2; without it, it cannot."""
    config, wm, quantizer = _setup(frame_stem_downsample=stem)
    wm.train()
    text, mask, state, clips = _inputs(config, b=8, n_clips=2)
    text, mask, state = text[:1].expand(8, -1, -1), mask[:1].expand(8, -1), state[:1].expand(8, -1)
    clips[0] = [ids[:1].expand_as(ids) for ids in clips[0]]
    bright = (torch.arange(8) % 2 == 1)[:, None, None, None]
    frame = torch.where(bright, 200.0, 50.0).expand(8, config.height, config.width, 3)
    clips[1] = [torch.where(bright, 1, 0).expand_as(ids).contiguous() for ids in clips[1]]
    opt = torch.optim.Adam(wm.parameters(), lr=3e-3)
    for _ in range(150):
        scale0 = wm(text, mask, state, clips, quantizer, [frame])[0][0]
        loss = F.cross_entropy(scale0.reshape(-1, config.codebook_size), clips[1][0].reshape(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
    if stem:
        assert loss.item() < 0.1, loss.item()
    else:
        assert loss.item() > 0.6, loss.item()  # ln 2 = 0.69: a coin toss


def test_expected_mode_is_deterministic_and_differentiable():
    config, wm, quantizer = _setup()
    text, mask, state, clips = _inputs(config)
    latents = [_latent(quantizer, c) for c in clips[:2]]
    a = wm.predict_clip(wm.context(text, mask, state, latents), quantizer, mode="expected")
    b = wm.predict_clip(wm.context(text, mask, state, latents), quantizer, mode="expected")
    assert a.log_prob is None
    torch.testing.assert_close(a.latent, b.latent, rtol=0, atol=0)
    a.latent.sum().backward()
    assert wm.head.weight.grad is not None and wm.head.weight.grad.abs().sum() > 0


def test_top_k_restricts_sampling():
    logits = torch.tensor([[3.0, 2.0, 1.0, 0.0]])
    logp = sampling_log_probs(logits, temperature=1.0, top_k=2)
    assert torch.isinf(logp[0, 2:]).all()
    torch.testing.assert_close(logp[0, :2].exp().sum(), torch.tensor(1.0))
    torch.testing.assert_close(sampling_log_probs(logits, 2.0, 0), (logits / 2).log_softmax(-1))


def test_loss_learns_a_fixed_next_clip():
    config, wm, quantizer = _setup()
    wm.train()
    text, mask, state, clips = _inputs(config)
    opt = torch.optim.Adam(wm.parameters(), lr=1e-2)
    first = wm.loss(text, mask, state, clips, quantizer).item()
    for _ in range(40):
        loss = wm.loss(text, mask, state, clips, quantizer)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first


def test_token_loss_scores_only_the_chosen_clips():
    config, wm, quantizer = _setup()
    text, mask, state, clips = _inputs(config, b=3)
    logits = wm(text, mask, state, clips, quantizer)
    everything = torch.ones(3, 2, dtype=torch.bool)
    torch.testing.assert_close(token_loss(logits, clips, everything), token_loss(logits, clips))
    # Sample 0 scores clip 1 only, sample 1 clip 2 only, sample 2 nothing: the mean over those tokens.
    scored = torch.tensor([[True, False], [False, True], [False, False]])
    per_token = [torch.nn.functional.cross_entropy(lg[b].reshape(-1, lg.shape[-1]), ids[b].reshape(-1),
                                                   reduction="none")
                 for b, c in ((0, 0), (1, 1)) for lg, ids in zip(logits[c], clips[1 + c])]
    torch.testing.assert_close(token_loss(logits, clips, scored), torch.cat(per_token).mean())
    assert token_loss(logits, clips, torch.zeros(3, 2, dtype=torch.bool)).item() == 0.0
