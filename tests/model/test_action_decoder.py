import pytest
import torch

from sb3_worldvln.model.action_decoder import (
    ActionDecoder,
    VideoActionTeacher,
    alignment_loss,
    bin_centers,
    calibrated_expected_action,
    expected_action,
    hl_gauss_targets,
    local_expected_action,
    value_to_bin,
)
from sb3_worldvln.model.config import make_config


def test_bins_have_one_centred_on_zero_and_round_trip():
    centers = bin_centers(21)
    assert centers[10].item() == pytest.approx(0.0, abs=1e-7)
    assert centers[0].item() == pytest.approx(-1 + 1 / 21)
    assert value_to_bin(centers, 21).tolist() == list(range(21))
    assert value_to_bin(torch.tensor([-1.0, 1.0, -5.0, 5.0, 0.04]), 21).tolist() == [0, 20, 0, 20, 10]


def test_hl_gauss_targets():
    t = hl_gauss_targets(torch.tensor([0.0, 0.5, 1.0]), 21, 0.75)
    torch.testing.assert_close(t.sum(-1), torch.ones(3))
    assert t[0].argmax().item() == 10
    # Symmetric around the centre bin; at sigma 0.75 bins the centre bin holds erf(0.5/(0.75 sqrt 2)).
    torch.testing.assert_close(t[0], t[0].flip(0))
    assert t[0, 10].item() == pytest.approx(torch.erf(torch.tensor(0.5 / (0.75 * 2**0.5))).item(), rel=1e-4)
    assert t[2].argmax().item() == 20
    # Expected value of the soft target: the value itself inside, pulled in at the edge (the mass
    # beyond 1 is cut off): by hand, bins 20/19/18 hold 0.408/0.088/0.004 of 0.5 -> 0.9345.
    assert expected_action(t.log()).tolist() == pytest.approx([0.0, 0.5, 0.9345], abs=0.002)


def test_calibrated_expected_action_undoes_the_targets_shortfall():
    values = torch.tensor([-1.0, -0.97, -0.5, 0.0, 0.3, 0.9, 1.0])
    for n_bins, sigma in ((21, 0.75), (11, 1.5)):
        perfect_fit = hl_gauss_targets(values, n_bins, sigma).log()
        expected = expected_action(perfect_fit)
        assert expected[-1].item() < 0.95  # the bias it undoes: 0.9345 at 21 bins (see above)
        calibrated = calibrated_expected_action(perfect_fit, sigma)
        assert calibrated.tolist() == pytest.approx(values.tolist(), abs=1e-4)
    # Mid-range values are left as they are; mass beyond what a target of 1 gives clamps to 1, and
    # a symmetric head stays at 0.
    inside = torch.randn(50, 21)
    inside[:, :3] = inside[:, -3:] = -30.0
    torch.testing.assert_close(calibrated_expected_action(inside, 0.75), expected_action(inside), atol=1e-3, rtol=0)
    top_bin = torch.full((1, 21), -30.0)
    top_bin[0, -1] = 0.0
    assert calibrated_expected_action(top_bin, 0.75).item() == pytest.approx(1.0, abs=1e-6)
    assert calibrated_expected_action(torch.zeros(1, 21), 0.75).item() == pytest.approx(0.0, abs=1e-6)


def test_local_expected_action_by_hand():
    # Five bins, centres -0.8 -0.4 0 0.4 0.8.
    probs = torch.tensor([[0.55, 0.1, 0.05, 0.05, 0.25],   # two modes: the full mean is -0.26
                          [0.05, 0.05, 0.3, 0.4, 0.2],     # mode inside: its bin and both neighbours
                          [0.1, 0.2, 0.4, 0.2, 0.1]])      # symmetric
    local = local_expected_action(probs.log())
    assert local.tolist() == pytest.approx([-0.48 / 0.65, 0.32 / 0.9, 0.0], abs=1e-6)
    assert expected_action(probs.log())[0].item() == pytest.approx(-0.26, abs=1e-6)
    # A window as wide as the bins is the full expectation; window 0 is the argmax centre.
    torch.testing.assert_close(local_expected_action(probs.log(), window=4), expected_action(probs.log()))
    assert local_expected_action(probs.log(), window=0).tolist() == pytest.approx([-0.8, 0.4, 0.0], abs=1e-6)


@pytest.mark.parametrize(
    "kw", [dict(), dict(action_dim=2, action_head="gaussian"), dict(segment_len=4, context_frames=4)]
)
def test_shapes(kw):
    config = make_config("tiny", height=32, width=32, **kw)
    dec, teacher = ActionDecoder(config), VideoActionTeacher(config)
    k, a, t = config.segment_len, config.action_dim, config.clip_latent_frames
    context = torch.randn(3, 1, config.latent_dim, 4, 4)
    clip = torch.randn(3, t, config.latent_dim, 4, 4)
    tokens = dec.embed(context, clip)
    rows, cols = config.decoder_grid
    assert tokens.shape == (3, k + 1, rows * cols, config.decoder_width)
    frames = torch.randint(0, 256, (3, k + 1, 32, 32, 3), dtype=torch.uint8)
    assert teacher.embed(frames).shape == tokens.shape
    expected = (3, k, a, config.n_bins) if config.action_head == "categorical" else (3, k, a)
    world_state = torch.randn(3, config.wm_width)
    assert dec(context, clip, world_state).shape == expected and teacher(frames).shape == expected
    assert dec.deterministic_action(dec(context, clip, world_state)).shape == (3, k, a)
    with pytest.raises(ValueError, match="world model's state"):
        dec(context, clip)


def test_world_state_projection_starts_at_zero_and_is_optional():
    config = make_config("tiny", height=32, width=32)
    dec = ActionDecoder(config)
    context = torch.randn(2, 1, config.latent_dim, 4, 4)
    clip = torch.randn(2, config.clip_latent_frames, config.latent_dim, 4, 4)
    # Zero-initialised: a decoder fresh from the teacher computes the teacher's function at first.
    torch.testing.assert_close(dec(context, clip, torch.randn(2, config.wm_width)),
                               dec(context, clip, torch.randn(2, config.wm_width)))
    plain = ActionDecoder(make_config("tiny", height=32, width=32, decoder_world_state=False))
    assert plain.world_state_in is None and plain(context, clip).shape == dec(context, clip, torch.zeros(2, 32)).shape


def test_teacher_backbone_transfers_to_the_decoder():
    config = make_config("tiny", height=32, width=32)
    dec, teacher = ActionDecoder(config), VideoActionTeacher(config)
    tokens = torch.randn(2, config.segment_len + 1, 4, config.decoder_width)
    assert not torch.allclose(dec.head_output(dec.features(tokens)), teacher.head_output(teacher.features(tokens)))
    dec.load_teacher_backbone(teacher)
    torch.testing.assert_close(dec.head_output(dec.features(tokens)), teacher.head_output(teacher.features(tokens)))
    assert alignment_loss(tokens, tokens).item() == 0.0


def test_categorical_decoder_learns_opposite_signs():
    """The calibration run's trap: +1 / -1 targets. Bins learn both; the expected value gets the sign."""
    torch.manual_seed(0)
    config = make_config("tiny", height=32, width=32, action_dim=1)
    dec = ActionDecoder(config)
    clip = torch.randn(2, config.clip_latent_frames, config.latent_dim, 4, 4)
    context = torch.zeros(2, 1, config.latent_dim, 4, 4)
    actions = torch.tensor([1.0, -1.0]).view(2, 1, 1).expand(2, config.segment_len, 1)
    opt = torch.optim.Adam(dec.parameters(), lr=3e-3)
    world_state = torch.zeros(2, config.wm_width)
    for _ in range(40):
        loss = dec.action_loss(dec(context, clip, world_state), actions)
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = dec.deterministic_action(dec(context, clip, world_state))
    assert (pred[0] > 0.7).all() and (pred[1] < -0.7).all(), pred.squeeze(-1)


def test_world_state_alone_carries_the_instruction():
    """Identical latents, opposite targets: only the world state tells them apart (e.g. "left" vs
    "right" with the same view), and the decoder learns both through it."""
    torch.manual_seed(0)
    config = make_config("tiny", height=32, width=32, action_dim=1)
    dec = ActionDecoder(config)
    clip = torch.randn(1, config.clip_latent_frames, config.latent_dim, 4, 4).expand(2, -1, -1, -1, -1)
    context = torch.zeros(2, 1, config.latent_dim, 4, 4)
    world_state = torch.randn(2, config.wm_width)
    actions = torch.tensor([1.0, -1.0]).view(2, 1, 1).expand(2, config.segment_len, 1)
    opt = torch.optim.Adam(dec.parameters(), lr=3e-3)
    for _ in range(60):
        loss = dec.action_loss(dec(context, clip, world_state), actions)
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = dec.deterministic_action(dec(context, clip, world_state))
    assert (pred[0] > 0.7).all() and (pred[1] < -0.7).all(), pred.squeeze(-1)
