import pytest
import torch

from sb3_worldvln.model.config import make_config
from sb3_worldvln.model.tokenizer import VideoTokenizer


def _config(**kw):
    return make_config("tiny", height=32, width=32, context_frames=4, segment_len=4, **kw)


def _videos(n: int, t: int, generator: torch.Generator) -> torch.Tensor:
    """Smooth colour ramps drifting over time: (n, t, 32, 32, 3) uint8."""
    g = torch.linspace(0, 1, 32)
    yy, xx = torch.meshgrid(g, g, indexing="ij")
    a, b, c = (torch.rand(n, 1, 3, 1, 1, generator=generator) for _ in range(3))
    shift = torch.rand(n, 1, 1, 1, 1, generator=generator) * torch.arange(t).view(1, t, 1, 1, 1) * 0.05
    img = a * (xx + shift) + b * yy + 0.3 * c
    return (img.clamp(0, 1) * 255).to(torch.uint8).permute(0, 1, 3, 4, 2)


def test_shapes_are_causal_video_layout():
    config = make_config("tiny")
    tok = VideoTokenizer(config)
    frames = torch.randint(0, 256, (2, 9, 64, 64, 3), dtype=torch.uint8)
    tokens = tok.encode(frames)
    # 9 frames = first frame + 2 groups of 4 -> 3 latent frames; scales 1, 2, 4, 8 of an 8x8 latent.
    assert [tuple(t.shape) for t in tokens] == [(2, 3, s, s) for s in (1, 2, 4, 8)]
    assert all(t.dtype == torch.int64 and t.max() < config.codebook_size for t in tokens)
    latent = tok.embed(tokens)
    assert latent.shape == (2, 3, config.latent_dim, 8, 8)
    assert tok.decode(latent).shape == (2, 9, 3, 64, 64)
    assert tok.decode(latent[:, 1:], first_frame=False).shape == (2, 8, 3, 64, 64)


def test_latent_frames_are_causal():
    tok = VideoTokenizer(_config())
    frames = torch.randint(0, 256, (1, 9, 32, 32, 3), dtype=torch.uint8)
    changed = frames.clone()
    changed[:, 5:] = 255 - changed[:, 5:]  # the second group of 4 frames only
    z, z2 = (tok.encode_continuous(tok.frames_to_float(f)) for f in (frames, changed))
    assert torch.equal(z[:, :2], z2[:, :2])
    assert not torch.allclose(z[:, 2], z2[:, 2])


def test_frame_count_must_fit_the_temporal_groups():
    tok = VideoTokenizer(_config())
    with pytest.raises(ValueError, match="need 1 \\+ n \\* 4 frames"):
        tok.encode(torch.zeros(1, 6, 32, 32, 3, dtype=torch.uint8))


def test_embed_of_tokens_is_the_quantised_latent():
    tok = VideoTokenizer(_config(codebook="per_scale"))
    frames = torch.randint(0, 256, (2, 5, 32, 32, 3), dtype=torch.uint8)
    z = tok.encode_continuous(tok.frames_to_float(frames))
    q = tok.quantize(z)
    torch.testing.assert_close(tok.embed(q.tokens), q.latent, rtol=0, atol=1e-5)
    # Next-scale inputs: scale s sees the sum of scales < s at its own grid.
    flat = [t.flatten(0, 1) for t in q.tokens]
    inputs = tok.quantizer.scale_inputs(flat)
    expected = tok.quantizer.downsample(tok.quantizer.embed(flat[:2]), 2)
    torch.testing.assert_close(inputs[1], expected)


def test_reconstruction_error_falls_as_scales_are_added():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    tok = VideoTokenizer(_config())
    opt = torch.optim.Adam(tok.parameters(), lr=1e-2)
    for _ in range(100):
        loss = tok.losses(_videos(8, 5, gen))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    frames = _videos(32, 5, gen)
    x = tok.frames_to_float(frames)
    latent_err, pixel_err = [], []
    with torch.no_grad():
        z = tok.encode_continuous(x)
        for s in range(1, tok.quantizer.num_scales + 1):
            q = tok.quantize(z, num_scales=s)
            latent_err.append((q.latent - z).pow(2).mean().item())
            pixel_err.append((tok.decode(q.latent) - x).pow(2).mean().item())
    assert all(b < a for a, b in zip(latent_err, latent_err[1:])), latent_err
    assert latent_err[-1] < 0.2 * latent_err[0], latent_err
    assert all(b < a for a, b in zip(pixel_err, pixel_err[1:])), pixel_err
    assert pixel_err[-1] < 0.9 * pixel_err[0], pixel_err


def _codes_in_use(quantizer, z: torch.Tensor) -> list[int]:
    """Distinct codes the (eval-mode) quantizer assigns to ``z`` at each scale."""
    quantizer.eval()
    with torch.no_grad():
        return [len(ids.unique()) for ids in quantizer.quantize(z).tokens]


def _collapsed_quantizer(threshold: float, pool: str = "finest"):
    """A quantizer whose codes all start far from the data, so one code wins every assignment."""
    quantizer = VideoTokenizer(_config(dead_code_threshold=threshold, codebook_size=32, dead_code_pool=pool)).quantizer
    with torch.no_grad():
        quantizer.codebooks.mul_(0.01).add_(5.0)
    return quantizer


def test_dead_codes_are_restarted_on_batch_residuals():
    torch.manual_seed(0)
    grid = _collapsed_quantizer(0.1).latent_size
    z_eval = torch.randn(64, 8, *grid)
    in_use = {}
    for threshold in (0.0, 0.1):
        torch.manual_seed(1)
        quantizer = _collapsed_quantizer(threshold)
        quantizer.train()
        for _ in range(16 * quantizer.RESTART_EVERY):  # restarts only: no optimiser moves the codes
            quantizer.quantize(torch.randn(16, 8, *grid))
        in_use[threshold] = _codes_in_use(quantizer, z_eval)
    assert max(in_use[0.0]) <= 2, in_use  # without restarts the far-away codes stay collapsed
    assert in_use[0.1][-1] >= 16, in_use  # restarted codes are real residuals: most get used
    assert sum(in_use[0.1]) > 4 * sum(in_use[0.0]), in_use


@pytest.mark.parametrize("pool", ["finest", "all"])
def test_shared_codebook_restarts_dead_codes_on_the_finest_scales_residuals(pool):
    # A code restarted on a coarse residual (which holds the bulk of the latent) takes over that scale's
    # assignments at once and shifts every finer residual: in a 64x64 run one such restart started a
    # collapse of the whole tokenizer within 15 steps. dead_code_pool="all" is the old behaviour.
    torch.manual_seed(0)
    quantizer = _collapsed_quantizer(0.1, pool)
    assert quantizer.codebooks.shape[0] == 1 and quantizer.num_scales == 3
    quantizer.train()
    for _ in range(quantizer.RESTART_EVERY - 1):
        quantizer.quantize(torch.randn(16, 8, *quantizer.latent_size))
    z = torch.randn(16, 8, *quantizer.latent_size)
    quantizer.eval()
    with torch.no_grad():
        coarse = quantizer.embed(quantizer.quantize(z).tokens[:-1])  # the finest grid is the latent's
    finest = (z - coarse).permute(0, 2, 3, 1).reshape(-1, z.shape[1])
    before = quantizer.codebooks.detach().clone()
    quantizer.train()
    quantizer.quantize(z)  # the RESTART_EVERY-th update: dead codes move
    after = quantizer.codebooks.detach()[0]
    moved = (after != before[0]).any(1)
    assert moved.sum() >= 16  # nearly every code is dead in a collapsed codebook
    distance = torch.cdist(after[moved], finest, compute_mode="donot_use_mm_for_euclid_dist").amin(1)
    if pool == "finest":
        assert distance.max() < 1e-5, distance
    else:  # some land on the coarse scales' residuals, far from every finest one
        assert distance.max() > 1, distance


def test_frozen_or_eval_quantizer_never_restarts():
    torch.manual_seed(0)
    for frozen in (True, False):
        quantizer = _collapsed_quantizer(0.1)
        quantizer.train(mode=frozen)  # frozen in train mode (a policy being trained), or eval mode
        quantizer.requires_grad_(not frozen)
        before = quantizer.codebooks.detach().clone()
        for _ in range(2 * quantizer.RESTART_EVERY):
            quantizer.quantize(torch.randn(16, 8, *quantizer.latent_size))
        torch.testing.assert_close(quantizer.codebooks.detach(), before, rtol=0, atol=0)
