import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from test_policy import FakeWorldVLNEnv, _obs_batch

from sb3_worldvln.features import WorldVLNExtractor, config_for_spaces

pytestmark = pytest.mark.usefixtures("one_thread")


def test_config_is_sized_by_the_spaces():
    env = FakeWorldVLNEnv(a=2, k=4, context_frames=4)
    config = config_for_spaces(env.observation_space, env.action_space, "tiny")
    assert (config.height, config.width, config.context_frames) == (32, 32, 4)
    assert (config.segment_len, config.action_dim, config.instruction_len) == (4, 2, 48)
    assert (config.vocab_size, config.state_dim) == (4096, 6)


def test_features_and_normalisation():
    torch.manual_seed(0)
    env = FakeWorldVLNEnv()
    extractor = WorldVLNExtractor(env.observation_space, preset="tiny")
    obs = _obs_batch()
    features = extractor(obs)
    assert features.shape == (3, extractor.features_dim) == (3, 32)
    # The extractor does / 255 and channels itself: uint8-valued floats and uint8 give the same tokens.
    as_uint8 = {**obs, "frames": obs["frames"].to(torch.uint8)}
    torch.testing.assert_close(extractor(as_uint8), features)
    # Context clips: first frame (1 latent frame) and one K = 8 clip (2 latent frames).
    clips = extractor.clip_latents(obs["frames"])
    assert [c.shape[1] for c in clips] == [1, 2]
    # The instruction matters (ids arrive as floats).
    other = {**obs, "instruction": obs["instruction"].clone()}
    other["instruction"][:, 1] = 99.0
    assert not torch.allclose(extractor(other), features)


def test_partial_oldest_context_clip():
    env = FakeWorldVLNEnv(context_frames=12)
    extractor = WorldVLNExtractor(env.observation_space, preset="tiny")
    frames = torch.randint(0, 256, (2, 13, 32, 32, 3)).float()
    assert [c.shape[1] for c in extractor.clip_latents(frames)] == [1, 1, 2]


@pytest.mark.parametrize(
    "space, message",
    [
        (spaces.Box(0, 255, (9, 32, 32, 3), np.uint8), "expects a Dict observation space"),
        (spaces.Dict(frames=spaces.Box(0, 255, (9, 32, 32, 3), np.uint8)), "\\['instruction'\\] are missing"),
        (spaces.Dict(frames=spaces.Box(0, 1, (9, 32, 32, 3), np.float32),
                     instruction=spaces.Box(0, 63, (8,), np.int64)), "'frames' is Box"),
        (spaces.Dict(frames=spaces.Box(0, 255, (9, 32, 32, 3), np.uint8),
                     instruction=spaces.Box(0, 63, (8,), np.int64),
                     depth=spaces.Box(0, 1, (32, 32), np.float32)), "cannot use keys \\['depth'\\]"),
    ],
)
def test_unsupported_observation_spaces_raise(space, message):
    with pytest.raises(ValueError, match=message):
        WorldVLNExtractor(space, preset="tiny")


def test_extractor_serves_a_standard_sb3_policy():
    """A direct observation-to-action baseline: SB3's MultiInputPolicy on WorldVLN context features."""
    env = make_vec_env(FakeWorldVLNEnv, n_envs=2, seed=0)
    model = PPO("MultiInputPolicy", env, n_steps=4, batch_size=8, n_epochs=1, seed=0,
                policy_kwargs=dict(features_extractor_class=WorldVLNExtractor,
                                   features_extractor_kwargs=dict(preset="tiny")))
    model.learn(8)
    assert model.predict(env.reset(), deterministic=True)[0].shape == (2, 8, 4)


def test_clip_tokens_feed_teacher_forcing_and_match_the_policy_context():
    torch.manual_seed(0)
    env = FakeWorldVLNEnv()
    extractor = WorldVLNExtractor(env.observation_space, preset="tiny").eval()
    obs = _obs_batch(2)
    nxt = torch.randint(0, 256, (2, 8, 32, 32, 3)).float()
    clips = extractor.clip_tokens(torch.cat([obs["frames"], nxt], 1))
    assert [c[0].shape[1] for c in clips] == [1, 2, 2]
    text, mask = extractor.text_encoder(obs["instruction"])
    logits = extractor.world_model(text, mask, obs["state"], clips, extractor.tokenizer.quantizer)
    # Teacher-forced logits of the target clip's coarsest scale equal the cached context's first step.
    ctx = extractor.context(obs)
    pred = extractor.world_model.predict_clip(ctx.cache, extractor.tokenizer.quantizer, tokens=clips[2])
    torch.testing.assert_close(pred.logits[0], logits[1][0], rtol=0, atol=1e-5)
    torch.testing.assert_close(pred.logits[-1], logits[1][-1], rtol=0, atol=1e-5)
