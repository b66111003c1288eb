import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.env_util import make_vec_env
from torch import nn

from sb3_worldvln.distributions import BinnedCategoricalDistribution
from sb3_worldvln.model.action_decoder import bin_centers, calibrated_expected_action
from sb3_worldvln.policy import WorldVLNPolicy

pytestmark = pytest.mark.usefixtures("one_thread")


class FakeWorldVLNEnv(gym.Env):
    """Same Dict spaces as the simulator at 32x32: the instruction's first id says whether the
    expert flies forward (+0.5) or backward (-0.5); reward is minus the mean action error."""

    def __init__(self, height=32, width=32, k=8, a=4, context_frames=8, segments=4):
        self.observation_space = spaces.Dict(
            frames=spaces.Box(0, 255, (1 + context_frames, height, width, 3), np.uint8),
            instruction=spaces.Box(0, 4095, (48,), np.int64),
            state=spaces.Box(-np.inf, np.inf, (6,), np.float32),
        )
        self.action_space = spaces.Box(-1, 1, (k, a), np.float32)
        self.segments = segments

    def _obs(self):
        frames = self.np_random.integers(0, 256, self.observation_space["frames"].shape, dtype=np.uint8)
        instruction = np.zeros(48, np.int64)
        instruction[:3] = (40 + self.sign, 7, 9)
        state = np.zeros(6, np.float32)
        state[5] = self.t / self.segments
        return dict(frames=frames, instruction=instruction, state=state)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.sign, self.t = int(self.np_random.integers(0, 2)), 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        target = np.zeros(self.action_space.shape, np.float32)
        target[:, 0] = 0.5 if self.sign else -0.5
        reward = -float(np.abs(np.asarray(action) - target).mean())
        return self._obs(), reward, self.t >= self.segments, False, {"expert_action": target}


def _obs_batch(env_count=3, seed=0):
    env = FakeWorldVLNEnv()
    obs = [env.reset(seed=seed + i)[0] for i in range(env_count)]
    return {k: torch.as_tensor(np.stack([o[k] for o in obs])).float() for k in obs[0]}


def _policy(**kw):
    torch.manual_seed(0)
    env = FakeWorldVLNEnv()
    return WorldVLNPolicy(env.observation_space, env.action_space, lambda _: 1e-3, preset="tiny", **kw)


def test_fake_env_passes_sb3_check():
    check_env(FakeWorldVLNEnv())


# ------------------------------------------------------------------------------------ distribution
def test_binned_distribution_log_prob_entropy_by_hand():
    dist = BinnedCategoricalDistribution(action_dim=2, n_bins=3)
    logits = torch.log(torch.tensor([[[0.2, 0.3, 0.5], [0.6, 0.2, 0.2]]]))
    dist.proba_distribution(logits)
    # Bins of [-1, 1] in thirds: -0.9 -> bin 0, 0.1 -> bin 1 (centre bin holds 0), 0.9 -> bin 2.
    actions = torch.tensor([[0.9, 0.1]])
    assert dist.log_prob(actions).item() == pytest.approx(np.log(0.5) + np.log(0.2), rel=1e-6)
    assert dist.log_prob(torch.tensor([[-0.9, 5.0]])).item() == pytest.approx(np.log(0.2) + np.log(0.2), rel=1e-6)
    h = -sum(p * np.log(p) for p in (0.2, 0.3, 0.5)) - sum(p * np.log(p) for p in (0.6, 0.2, 0.2))
    assert dist.entropy().item() == pytest.approx(h, rel=1e-6)
    # Centres -2/3, 0, 2/3: expected values 0.5 * 2/3 - 0.2 * 2/3 = 0.2 and -0.6 * 2/3 + 0.2 * 2/3.
    assert dist.mode()[0].tolist() == pytest.approx([0.2, -0.8 / 3], abs=1e-6)
    argmax = BinnedCategoricalDistribution(2, 3, "argmax").proba_distribution(logits)
    assert argmax.mode()[0].tolist() == pytest.approx([2 / 3, -2 / 3], abs=1e-6)
    # Around the most likely bin (both neighbours of a centre bin, one of an end bin): (0.5 * 2/3) / 0.8
    # for the first value, (-0.6 * 2/3) / 0.8 for the second.
    local = BinnedCategoricalDistribution(2, 3, "local").proba_distribution(logits)
    assert local.mode()[0].tolist() == pytest.approx([5 / 12, -0.5], abs=1e-6)
    calibrated = BinnedCategoricalDistribution(2, 3, "calibrated", hl_gauss_sigma=0.5).proba_distribution(logits)
    torch.testing.assert_close(calibrated.mode(), calibrated_expected_action(logits.log_softmax(-1), 0.5))


def test_sampled_actions_map_back_to_their_bins():
    torch.manual_seed(0)
    dist = BinnedCategoricalDistribution(action_dim=32, n_bins=21)
    dist.proba_distribution(torch.randn(64, 32, 21))
    actions = dist.sample()
    assert set(torch.unique(actions).tolist()) <= set(bin_centers(21).tolist())
    # log_prob recomputed from float32 buffer values equals the log-prob of the sampled bins.
    stored = torch.as_tensor(actions.numpy().astype(np.float32))
    bins = torch.round((actions + 1) * 21 / 2 - 0.5).long()
    expected = dist.logits.gather(-1, bins[..., None]).squeeze(-1).sum(-1)
    torch.testing.assert_close(dist.log_prob(stored), expected)
    with pytest.raises(ValueError, match="deterministic_mode"):
        BinnedCategoricalDistribution(4, 21, "median")


# ---------------------------------------------------------------------------------------- policy
@pytest.mark.parametrize(
    "kw", [dict(), dict(action_head="gaussian"), dict(latent_sampling=True), dict(direct_mapping=True),
           dict(latent_sampling=True, frame_stem_downsample=8), dict(direct_mapping=True, frame_stem_downsample=8)]
)
def test_forward_shapes_and_log_probs(kw):
    policy = _policy(**kw)
    obs = _obs_batch()
    actions, values, log_prob = policy(obs)
    assert actions.shape == (3, 8, 4) and values.shape == (3, 1) and log_prob.shape == (3,)
    assert actions.abs().max() <= 1 or kw.get("action_head") == "gaussian"
    sample = policy.sample_segment(obs)
    ev = policy.evaluate_segment(obs, sample.actions, sample.latent_tokens)
    torch.testing.assert_close(ev.log_prob, sample.log_prob, rtol=0, atol=1e-4)
    torch.testing.assert_close(ev.values, sample.values)
    if kw.get("latent_sampling"):
        assert (sample.latent_log_prob < 0).all()
        torch.testing.assert_close(sample.log_prob, sample.latent_log_prob + sample.action_log_prob)
        with pytest.raises(ValueError, match="latent_tokens"):
            policy.evaluate_segment(obs, sample.actions)
        with pytest.raises(ValueError, match="evaluate_segment"):
            policy.evaluate_actions(obs, sample.actions.flatten(1))
    else:
        values, lp, entropy = policy.evaluate_actions(obs, sample.actions.flatten(1))
        torch.testing.assert_close(lp, sample.log_prob, rtol=0, atol=1e-4)
        assert entropy.shape == (3,)


def test_direct_mapping_decides_from_the_current_latent_without_predicting():
    policy = _policy(direct_mapping=True)
    obs = _obs_batch()
    ctx = policy.encode_observation(obs)
    clip = policy._next_clip(ctx, "expected")
    # The held clip is the newest observed latent repeated; the world state is the pooled context.
    for t in range(clip.latent.shape[1]):
        torch.testing.assert_close(clip.latent[:, t], ctx.last_latent[:, 0])
    torch.testing.assert_close(clip.world_state, ctx.features)
    # Its actions do not depend on the world model's token head (it is never consulted).
    before = policy(obs, deterministic=True)[0]
    with torch.no_grad():
        policy.world_model.head.weight.add_(1.0)
    torch.testing.assert_close(policy(obs, deterministic=True)[0], before)
    with pytest.raises(ValueError, match="direct_mapping=True predicts none"):
        _policy(direct_mapping=True, latent_sampling=True)
    with pytest.raises(ValueError, match="decoder_world_state=True"):
        _policy(direct_mapping=True, decoder_world_state=False)


def test_decoder_reads_the_world_state_of_the_prediction():
    policy = _policy()
    obs = _obs_batch()
    ctx = policy.encode_observation(obs)
    pred = policy._next_clip(ctx, "expected")
    assert pred.world_state.shape == (3, policy.config.wm_width)
    with torch.no_grad():
        policy.action_decoder.world_state_in.weight.normal_()
    # Same latent, different world state -> different action distribution.
    a = policy.action_decoder(ctx.last_latent, pred.latent, pred.world_state)
    b = policy.action_decoder(ctx.last_latent, pred.latent, torch.zeros_like(pred.world_state))
    assert not torch.allclose(a, b)


def test_latent_tokens_round_trip():
    policy = _policy(latent_sampling=True)
    sample = policy.sample_segment(_obs_batch())
    tokens = policy.unflatten_tokens(sample.latent_tokens.float())
    torch.testing.assert_close(policy.flatten_tokens(tokens), sample.latent_tokens)
    latent = policy.extractor.tokenizer.embed(tokens)
    torch.testing.assert_close(latent, sample.latent, rtol=0, atol=1e-5)


def test_deterministic_predictions_are_repeatable_and_reference_is_frozen():
    policy = _policy()
    obs = _obs_batch()
    a1 = policy.sample_segment(obs, deterministic=True).actions
    a2 = policy.sample_segment(obs, deterministic=True).actions
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    ref = policy.make_reference()
    assert all(not p.requires_grad for p in ref.parameters()) and ref.optimizer is None
    assert policy.optimizer is not None
    torch.testing.assert_close(ref.sample_segment(obs, deterministic=True).actions, a1)


def test_tokenizer_is_frozen_and_not_optimised():
    policy = _policy()
    tokenizer_params = {id(p) for p in policy.extractor.tokenizer.parameters()}
    optimised = {id(p) for group in policy.optimizer.param_groups for p in group["params"]}
    assert tokenizer_params and not tokenizer_params & optimised
    assert {id(p) for p in policy.action_decoder.parameters()} <= optimised


def test_highway_action_shape():
    env = FakeWorldVLNEnv(a=2, k=4, context_frames=4)
    policy = WorldVLNPolicy(env.observation_space, env.action_space, lambda _: 1e-3, preset="tiny")
    obs = {k: torch.as_tensor(v[None]).float() for k, v in env.reset(seed=0)[0].items()}
    actions, _ = policy.predict({k: v.numpy() for k, v in obs.items()}, deterministic=True)
    assert actions.shape == (1, 4, 2)


def test_bad_spaces_and_overrides_raise():
    env = FakeWorldVLNEnv()
    with pytest.raises(ValueError, match="expects a Dict observation space"):
        WorldVLNPolicy(env.observation_space["frames"], env.action_space, lambda _: 1e-3, preset="tiny")
    with pytest.raises(ValueError, match="Box\\(-1, 1, \\(K, A\\)\\)"):
        WorldVLNPolicy(env.observation_space, spaces.Box(-1, 1, (32,)), lambda _: 1e-3, preset="tiny")
    with pytest.raises(ValueError, match="segment_len=4 contradicts"):
        WorldVLNPolicy(env.observation_space, env.action_space, lambda _: 1e-3, preset="tiny", segment_len=4)
    with pytest.raises(ValueError, match="unknown WorldVLNConfig keys"):
        WorldVLNPolicy(env.observation_space, env.action_space, lambda _: 1e-3, preset="tiny", wm_depth=3)


def test_grpo_and_policy_zips_keep_their_sizes_when_the_preset_changes(tmp_path, monkeypatch):
    from sb3_worldvln import GRPO
    from sb3_worldvln.model import config as model_config

    env = make_vec_env(FakeWorldVLNEnv, n_envs=2, seed=0)
    model = GRPO(WorldVLNPolicy, env, n_steps=4, group_size=2, batch_size=8, seed=0,
                 policy_kwargs={"preset": "tiny", "wm_layers": 1})
    obs = env.reset()
    expected = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "grpo.zip")
    model.policy.save(tmp_path / "policy.pt")
    # A later release redefines "tiny": zips saved before must still rebuild the sizes they were saved with.
    monkeypatch.setitem(model_config.PRESETS, "tiny", {**model_config.PRESETS["tiny"], "wm_width": 48,
                                                       "latent_dim": 4, "codebook_size": 16})
    assert model_config.make_config("tiny").wm_width == 48
    for loaded in (GRPO.load(tmp_path / "grpo.zip", env=env).policy, WorldVLNPolicy.load(tmp_path / "policy.pt")):
        assert loaded.config == model.policy.config
        np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], expected, atol=1e-6)


def test_a_zip_saved_before_a_field_existed_rebuilds_the_model_it_saved(tmp_path, monkeypatch):
    import json
    import zipfile

    from sb3_worldvln import GRPO
    from sb3_worldvln.model import config as model_config

    env = make_vec_env(FakeWorldVLNEnv, n_envs=2, seed=0)
    model = GRPO(WorldVLNPolicy, env, n_steps=4, group_size=2, batch_size=8, seed=0,
                 policy_kwargs={"preset": "tiny", **model_config.FIELDS_ADDED_LATER})
    obs = env.reset()
    expected = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "new.zip")
    # The zip an older version wrote: its spelled-out config lacks the fields added since.
    with zipfile.ZipFile(tmp_path / "new.zip") as new, zipfile.ZipFile(tmp_path / "old.zip", "w") as old:
        for name in new.namelist():
            content = new.read(name)
            if name == "data":
                data = json.loads(content)
                for key in model_config.FIELDS_ADDED_LATER:
                    del data["policy_kwargs"][key]
                content = json.dumps(data).encode()
            old.writestr(name, content)
    # A later release turns the number embedding on for "tiny": the old zip still has none.
    monkeypatch.setitem(model_config.PRESETS, "tiny", {**model_config.PRESETS["tiny"], "number_embedding": True,
                                                       "dead_code_pool": "finest"})
    loaded = GRPO.load(tmp_path / "old.zip", env=env).policy
    assert loaded.config == model.policy.config
    assert loaded.extractor.text_encoder.number is None
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], expected, atol=1e-6)
    # A new model (overrides that are not a whole saved config) gets today's values.
    assert _policy().config.dead_code_pool == "finest"
    assert _policy(number_embedding=False).config.first_digit_id == model_config.WorldVLNConfig.first_digit_id


def test_ppo_trains_and_save_load_predicts_identically(tmp_path):
    env = make_vec_env(FakeWorldVLNEnv, n_envs=2, seed=0)
    model = PPO(WorldVLNPolicy, env, n_steps=8, batch_size=8, n_epochs=1, seed=0,
                policy_kwargs={"preset": "tiny", "wm_layers": 1, "number_embedding": True, "frame_stem_downsample": 8})
    before = [p.detach().clone() for p in model.policy.action_decoder.parameters()]
    model.learn(16)
    after = list(model.policy.action_decoder.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after))
    obs = env.reset()
    a1, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "m.zip")
    loaded = PPO.load(tmp_path / "m.zip", env=env)
    a2, _ = loaded.predict(obs, deterministic=True)
    assert loaded.policy.config.number_embedding and loaded.policy.extractor.text_encoder.number is not None
    assert loaded.policy.world_model.frame_stem is not None
    assert a1.shape == (2, 8, 4)
    np.testing.assert_allclose(a1, a2, atol=1e-6)
    # The policy alone round-trips too (SB3's policy.save uses _get_constructor_parameters).
    model.policy.save(tmp_path / "policy.pt")
    alone = WorldVLNPolicy.load(tmp_path / "policy.pt")
    np.testing.assert_allclose(alone.predict(obs, deterministic=True)[0], a1, atol=1e-6)


def test_net_arch_and_activation_size_the_value_head_and_survive_save_load(tmp_path):
    # What rl_zoo3's PPO / A2C -optimize samplers put into policy_kwargs: pi is not used, vf sizes the head.
    env = make_vec_env(FakeWorldVLNEnv, n_envs=2, seed=0)
    model = PPO(WorldVLNPolicy, env, n_steps=4, batch_size=8, n_epochs=1, seed=0,
                policy_kwargs={"preset": "tiny", "net_arch": {"pi": [64], "vf": [24, 12]}, "activation_fn": nn.Tanh})
    head = model.policy.value_net
    assert [m.out_features for m in head if isinstance(m, nn.Linear)] == [24, 12, 1]
    assert sum(isinstance(m, nn.Tanh) for m in head) == 2
    model.learn(8)
    model.save(tmp_path / "m.zip")
    loaded = PPO.load(tmp_path / "m.zip", env=env).policy
    assert [m.out_features for m in loaded.value_net if isinstance(m, nn.Linear)] == [24, 12, 1]
    obs = {k: torch.as_tensor(v).float() for k, v in env.reset().items()}
    torch.testing.assert_close(loaded.predict_values(obs), model.policy.predict_values(obs))
    # A list sizes it the same way; an empty list leaves a linear head; the default is one value_hidden layer.
    assert [m.out_features for m in _policy(net_arch=[16]).value_net if isinstance(m, nn.Linear)] == [16, 1]
    assert [m.out_features for m in _policy(net_arch=[]).value_net if isinstance(m, nn.Linear)] == [1]
    default = _policy()
    assert [m.out_features for m in default.value_net if isinstance(m, nn.Linear)] == [default.config.value_hidden, 1]
    for bad in ([0], {"vf": [8.5]}, "small"):
        with pytest.raises(ValueError, match="net_arch=.* is not valid"):
            _policy(net_arch=bad)


def test_set_deterministic_mode_switches_expected_and_argmax_bin_centres():
    policy = _policy()
    obs = {k: v.numpy() for k, v in _obs_batch().items()}
    expected, _ = policy.predict(obs, deterministic=True)
    policy.set_deterministic_mode("argmax")
    argmax, _ = policy.predict(obs, deterministic=True)
    centres = bin_centers(policy.config.n_bins, torch.device("cpu")).numpy()
    on_centre = lambda a: np.isclose(a[..., None], centres, atol=1e-6).any(-1)  # noqa: E731
    assert on_centre(argmax).all() and not on_centre(expected).all()
    policy.set_deterministic_mode("local")
    local, _ = policy.predict(obs, deterministic=True)
    assert (np.abs(local - argmax) <= 2.0 / policy.config.n_bins + 1e-6).all() and not on_centre(local).all()
    policy.set_deterministic_mode("calibrated")
    calibrated, _ = policy.predict(obs, deterministic=True)
    # Pulled out towards +-1 from the expected value, never in; equal in mid-range.
    assert (np.abs(calibrated) >= np.abs(expected) - 1e-4).all() and (np.abs(calibrated) <= 1).all()
    mid = np.abs(expected) < 0.5
    np.testing.assert_allclose(calibrated[mid], expected[mid], atol=1e-3)
    policy.set_deterministic_mode("expected")
    np.testing.assert_allclose(policy.predict(obs, deterministic=True)[0], expected, atol=1e-6)
    with pytest.raises(ValueError, match="deterministic_mode='mode' is not valid"):
        policy.set_deterministic_mode("mode")
