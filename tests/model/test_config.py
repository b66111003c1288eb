import pytest

from sb3_worldvln.model.config import PRESETS, WorldVLNConfig, config_with, make_config


@pytest.mark.parametrize("preset, scales", [("tiny", (1, 2, 4, 8)), ("small", (1, 2, 4)), ("base", (1, 2, 4, 8))])
def test_presets_build(preset, scales):
    assert set(PRESETS) == {"tiny", "small", "base"}
    config = make_config(preset)
    assert config.scales == scales  # 64x64 frames: spatial x8 -> 8x8 latents, x16 (small) -> 4x4
    assert config.clip_latent_frames == 2  # K = 8 frames, temporal x4
    assert config.num_frames == 9


def test_sizes_follow_the_image_and_segment():
    config = make_config("tiny", height=32, width=48, segment_len=4, context_frames=4, action_dim=2)
    assert (config.latent_height, config.latent_width) == (4, 6)
    assert config.scales == (1, 2, 4, 6)
    assert config.scale_grids[-1] == (4, 6)
    assert config.clip_latent_frames == 1


def test_unknown_key_lists_valid_keys():
    with pytest.raises(ValueError, match="unknown WorldVLNConfig keys \\['widht'\\].*valid keys.*'width'"):
        make_config("tiny", widht=32)


def test_unknown_preset():
    with pytest.raises(ValueError, match="preset='huge'.*tiny"):
        make_config("huge")


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(height=60), "height=60 must be a multiple of spatial_downsample=8"),
        (dict(segment_len=6), "segment_len=6 must be a multiple of temporal_downsample=4"),
        (dict(n_bins=20), "n_bins=20 must be odd"),
        (dict(wm_width=30, wm_heads=4), "wm_width=30 must be a multiple of wm_heads=4"),
        (dict(scales=(1, 2, 4)), "must end at the larger latent side 8"),
        (dict(scales=(2, 1, 8)), "strictly increasing"),
        (dict(temperature=0.0), "temperature=0.0 must be > 0"),
        (dict(action_head="beta"), "action_head='beta'"),
        (dict(dropout=1.0), "dropout=1.0 is out of range"),
        (dict(wm_layers=0), "wm_layers=0 is out of range; valid: 1 to 256"),
        (dict(dead_code_pool="coarse"), "dead_code_pool='coarse' is not valid; choose one of"),
        (dict(frame_stem_downsample=3), "frame_stem_downsample=3 must be 0 \\(off\\) or a power of two"),
        (dict(frame_stem_downsample=128), "frame_stem_downsample=128 .* divides height=64 and width=64"),
    ],
)
def test_validation_names_the_field_and_range(overrides, message):
    with pytest.raises(ValueError, match=message):
        make_config("tiny", **overrides)


def test_config_with_rederives_scales():
    config = config_with(make_config("tiny"), height=32, width=32)
    assert config.scales == (1, 2, 4)
    assert isinstance(config, WorldVLNConfig)
