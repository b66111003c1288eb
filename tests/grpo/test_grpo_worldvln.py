"""GRPO with the WorldVLN policy on the simulator: learn, save/load with the reference, and the
latent-sampling segment protocol (stored latent tokens re-evaluate to the sampled log-probability)."""

import numpy as np
import pytest
import torch as th

from sb3_worldvln.grpo import GRPO

vec_env = pytest.importorskip("sb3_worldvln.envs.vec_env")
pytest.importorskip("sb3_worldvln.policy")

# 32x32 frames, 1 + 4 frames of context, K = 4: the smallest shapes the tiny preset accepts
# (temporal_downsample 4 must divide context_frames and K).
ENV = dict(height=32, width=32, context_frames=4, segment_len=4, max_segments=2)
FAST = dict(n_steps=2, batch_size=8, n_epochs=1, learning_rate=1e-3, seed=0)


pytestmark = pytest.mark.usefixtures("one_thread")


def _params(module: th.nn.Module) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


@pytest.mark.parametrize("suite", ["uavflow", "indoor"])
def test_learn_save_load_keeps_policy_and_reference(tmp_path, suite):
    env = vec_env.AerialVLNVecEnv(4, suite=suite, **ENV)
    model = GRPO("WorldVLNPolicy", env, policy_kwargs={"preset": "tiny"}, **FAST)
    assert type(model.policy).__name__ == "WorldVLNPolicy" and model._latent_mode
    reference = _params(model.ref_policy)
    model.learn(16)
    assert model.num_timesteps >= 16
    changed = _params(model.policy)
    assert any(not th.equal(changed[k], reference[k]) for k in reference), "the update changed nothing"
    # The reference stays the policy as built.
    assert all(th.equal(v, reference[k]) for k, v in model.ref_policy.state_dict().items())

    obs = env.reset()
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (4, 4, 4) and np.all(np.abs(actions) <= 1)
    model.save(tmp_path / "grpo")
    loaded = GRPO.load(tmp_path / "grpo.zip", env=env)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], actions, atol=1e-5)
    assert all(th.equal(v, reference[k]) for k, v in loaded.ref_policy.state_dict().items())
    assert all(th.equal(v, changed[k]) for k, v in loaded.policy.state_dict().items())
    assert not any(p.requires_grad for p in loaded.ref_policy.parameters())


def test_latent_sampling_tokens_re_evaluate_to_the_sampled_log_prob():
    env = vec_env.AerialVLNVecEnv(4, **ENV)
    model = GRPO("WorldVLNPolicy", env, policy_kwargs={"preset": "tiny", "latent_sampling": True}, **FAST)
    _, callback = model._setup_learn(10_000, None)
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    buf = model.rollout_buffer
    tokens = buf.extras["latent_tokens"]
    assert tokens.dtype == np.int64 and tokens.shape[:3] == buf.valid.shape
    assert len(np.unique(tokens[buf.valid])) > 1, "latent tokens were not sampled"

    # First epoch, before any step: the ratio of every stored segment is exactly 1, and the policy's
    # joint log-probability is not the action's alone (the tokens' log-probability is included).
    model.policy.set_training_mode(True)
    batch = next(buf.get(None))
    with th.no_grad():
        log_prob, entropy = model._evaluate(model.policy, batch.observations, batch.actions, batch.extras)
        action_only = model.policy.evaluate_segment(
            batch.observations, batch.actions, batch.extras["latent_tokens"]
        ).action_log_prob
    th.testing.assert_close(log_prob, batch.old_log_prob, rtol=0, atol=1e-4)
    assert (log_prob < action_only - 1e-3).all()
    assert entropy is not None and entropy.shape == log_prob.shape
    # The reference is the policy as built, so its log-probabilities match too.
    th.testing.assert_close(batch.ref_log_prob, batch.old_log_prob, rtol=0, atol=1e-4)

    _, stats = model.batch_loss(batch, clip_range=0.2)
    assert stats["clip_fraction"] == 0.0
    assert abs(stats["approx_kl"]) < 1e-5


def test_freeze_blocks_keeps_the_first_world_model_blocks():
    env = vec_env.AerialVLNVecEnv(4, **ENV)
    kwargs = {"preset": "tiny", "wm_layers": 2}
    model = GRPO("WorldVLNPolicy", env, policy_kwargs=kwargs, freeze_blocks=1, **FAST)
    blocks = model.policy.world_model.blocks
    first, second = _params(blocks[0]), _params(blocks[1])
    model.learn(16)
    assert all(th.equal(v, first[k]) for k, v in blocks[0].state_dict().items())
    assert any(not th.equal(v, second[k]) for k, v in blocks[1].state_dict().items())
    with pytest.raises(ValueError, match="n=3 is out of range"):
        model.policy.freeze_world_model_blocks(3)
