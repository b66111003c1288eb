import copy
import importlib.util
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th
from grpo_toy_env import GoalReachEnv, make_vec_env
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.policies import ActorCriticPolicy, MultiInputActorCriticPolicy
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

from sb3_worldvln.grpo import GRPO

SMALL = dict(
    n_steps=4, batch_size=32, n_epochs=2, learning_rate=1e-3, policy_kwargs=dict(net_arch=[16]), seed=0
)


def _collect(model: GRPO) -> None:
    _, callback = model._setup_learn(10_000, None)
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)


def _params(module: nn.Module) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_n_envs_must_be_a_multiple_of_group_size():
    with pytest.raises(ValueError, match="multiple of group_size=4"):
        GRPO("MultiInputPolicy", make_vec_env(6), **SMALL)


def test_invalid_arguments_name_the_value():
    with pytest.raises(ValueError, match="advantage_mode='median'"):
        GRPO("MultiInputPolicy", make_vec_env(4), advantage_mode="median")
    with pytest.raises(ValueError, match="group_size=1"):
        GRPO("MultiInputPolicy", make_vec_env(4), group_size=1)


def test_worldvln_policy_alias_resolves_or_explains():
    model = GRPO("MultiInputPolicy", make_vec_env(4), **SMALL)
    if importlib.util.find_spec("sb3_worldvln.policy") is None:
        with pytest.raises(ValueError, match="WorldVLNPolicy.*sb3_worldvln.policy"):
            model._get_policy_from_name("WorldVLNPolicy")
    else:
        assert model._get_policy_from_name("WorldVLNPolicy").__name__ == "WorldVLNPolicy"
    assert model._get_policy_from_name("MlpPolicy") is ActorCriticPolicy
    assert model._get_policy_from_name("MultiInputPolicy") is MultiInputActorCriticPolicy


def test_group_members_start_identically_and_groups_differ():
    model = GRPO("MultiInputPolicy", make_vec_env(12), group_size=4, **SMALL)
    assert model._exact
    _collect(model)
    first = model.rollout_buffer.observations["delta"][0, 0].reshape(3, 4, 2)
    assert (first == first[:, :1]).all()
    assert len({tuple(group[0]) for group in first}) == 3


def test_shared_seed_fallback_warns_and_still_starts_identically():
    with pytest.warns(UserWarning, match="approximate"):
        model = GRPO("MultiInputPolicy", make_vec_env(8, exact=False), **SMALL)
    assert not model._exact
    _collect(model)
    first = model.rollout_buffer.observations["delta"][0, 0].reshape(2, 4, 2)
    assert (first == first[:, :1]).all() and not (first[0, 0] == first[1, 0]).all()


def test_early_members_are_masked_and_expert_matches_the_acting_state():
    env = make_vec_env(8, success_radius=1.3, max_segments=6)
    model = GRPO("MultiInputPolicy", env, **{**SMALL, "n_steps": 6})
    _collect(model)
    buf = model.rollout_buffer
    valid = buf.valid[0]
    lengths = valid.sum(axis=0)
    # each column is a prefix, lengths differ, and the round ran as long as its longest member
    assert all(valid[: n, i].all() and not valid[n:, i].any() for i, n in enumerate(lengths))
    assert lengths.min() < lengths.max()
    # the stored expert is the expert of the state the segment was chosen from
    delta = buf.observations["delta"][0][valid]
    expected = np.clip(delta / (2 * 0.5), -1, 1)[:, None, :].repeat(2, axis=1)
    np.testing.assert_allclose(buf.expert[0][valid], expected, rtol=1e-5, atol=1e-6)
    assert buf.has_expert[0][valid].all()


def _corrupt_masked(buf) -> None:
    masked = ~buf.valid
    for array in [*buf.observations.values(), buf.actions, buf.executed, buf.expert]:
        array[masked] = np.nan
    for array in (buf.log_prob, buf.ref_log_prob, buf.env_reward, buf.goal_distance):
        array[masked] = 1e30
    buf.has_expert[masked] = ~buf.has_expert[masked]
    buf.has_distance[masked] = ~buf.has_distance[masked]


def test_masked_steps_contribute_nothing_to_the_update():
    env = make_vec_env(8, success_radius=1.3, max_segments=6)
    model = GRPO("MultiInputPolicy", env, **{**SMALL, "n_steps": 6, "n_rounds": 2})
    _collect(model)
    buf = model.rollout_buffer
    assert (~buf.valid[:, : buf.valid.sum(axis=1).max()]).any(), "the rollout must contain masked steps"
    state = copy.deepcopy(model.policy.state_dict()), copy.deepcopy(model.policy.optimizer.state_dict())
    rng_state = copy.deepcopy(model._rng.bit_generator.state)

    advantages = buf.advantages.copy()
    model.train()
    trained = _params(model.policy)

    model.policy.load_state_dict(state[0])
    model.policy.optimizer.load_state_dict(state[1])
    model._rng.bit_generator.state = rng_state
    _corrupt_masked(buf)
    buf.compute_rewards_and_advantages(
        model.reward_config, model.advantage_mode, model.gamma, model.advantage_eps
    )
    np.testing.assert_array_equal(buf.advantages, advantages)
    model.train()
    for key, value in _params(model.policy).items():
        assert th.equal(value, trained[key]), key
    assert any(not th.equal(trained[k], v) for k, v in state[0].items())


def test_save_load_round_trip_keeps_predictions_and_reference(tmp_path):
    model = GRPO("MultiInputPolicy", make_vec_env(8), **SMALL)
    initial = _params(model.policy)
    assert all(th.equal(v, initial[k]) for k, v in model.ref_policy.state_dict().items())
    assert not any(p.requires_grad for p in model.ref_policy.parameters())
    model.learn(300)
    assert all(th.equal(v, initial[k]) for k, v in model.ref_policy.state_dict().items())
    trained = _params(model.policy)
    assert any(not th.equal(trained[k], initial[k]) for k in trained)

    model.save(tmp_path / "grpo")
    loaded = GRPO.load(tmp_path / "grpo", env=make_vec_env(8))
    obs = {"delta": np.random.default_rng(0).normal(size=(5, 2)).astype(np.float32),
           "position": np.zeros((5, 2), np.float32)}
    np.testing.assert_array_equal(
        loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
    )
    for key, value in loaded.ref_policy.state_dict().items():
        assert th.equal(value, initial[key]), key
    assert all(th.equal(v, trained[k]) for k, v in loaded.policy.state_dict().items())
    assert loaded.group_size == 4 and loaded.kl_coef == model.kl_coef
    loaded.learn(100)  # training continues after a load


def test_mlp_policy_box_obs_callbacks_and_set_env(tmp_path):
    model = GRPO("MlpPolicy", make_vec_env(4, dict_obs=False), **SMALL)
    eval_env = DummyVecEnv([lambda: Monitor(GoalReachEnv(dict_obs=False))])
    eval_cb = EvalCallback(eval_env, eval_freq=20, n_eval_episodes=2, log_path=str(tmp_path), verbose=0)
    ckpt_cb = CheckpointCallback(save_freq=20, save_path=str(tmp_path), name_prefix="grpo")
    model.learn(200, callback=[eval_cb, ckpt_cb], progress_bar=False)
    assert len(eval_cb.evaluations_results) > 0
    assert list(tmp_path.glob("grpo_*_steps.zip"))
    model.set_env(make_vec_env(4, dict_obs=False))
    model.learn(50)


def test_logged_terms(tmp_path):
    model = GRPO("MultiInputPolicy", make_vec_env(8), **SMALL)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(200)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    keys = ["rollout/r_traj", "rollout/r_task", "rollout/r_ref", "rollout/reward", "rollout/success_rate",
            "rollout/truncated_fraction", "train/clip_fraction", "train/approx_kl", "train/kl_ref",
            "train/zero_std_fraction", "train/advantage_mean", "train/advantage_std", "train/policy_loss"]
    for key in keys:
        assert key in header, key
    assert any(k.startswith("rollout/success_rate/") for k in header)


def test_learning_rate_schedule_is_applied():
    model = GRPO("MultiInputPolicy", make_vec_env(4), **{**SMALL, "learning_rate": lambda p: 1e-3 * p})
    model.learn(100)
    lr = model.policy.optimizer.param_groups[0]["lr"]
    assert lr == pytest.approx(1e-3 * model._current_progress_remaining) and lr < 1e-3


class FreezablePolicy(MultiInputActorCriticPolicy):
    def freeze_world_model_blocks(self, n: int) -> None:
        self.frozen = [m for m in self.mlp_extractor.policy_net if isinstance(m, nn.Linear)][:n]
        for layer in self.frozen:
            layer.requires_grad_(False)


def test_freeze_blocks_through_the_policy_and_warning_otherwise():
    kwargs = {**SMALL, "policy_kwargs": dict(net_arch=[16, 16])}
    model = GRPO(FreezablePolicy, make_vec_env(4), freeze_blocks=1, **kwargs)
    frozen = copy.deepcopy(model.policy.frozen[0].state_dict())
    head = model.policy.action_net.weight.detach().clone()
    model.learn(200)
    assert all(th.equal(v, frozen[k]) for k, v in model.policy.frozen[0].state_dict().items())
    assert not th.equal(model.policy.action_net.weight, head)
    with pytest.warns(UserWarning, match="freeze_blocks=2 is ignored"):
        GRPO("MultiInputPolicy", make_vec_env(4), freeze_blocks=2, **SMALL)


class LatentPolicy(MultiInputActorCriticPolicy):
    """Samples a categorical latent token before the action: log p(z) + log p(a)."""

    def __init__(self, observation_space, action_space, lr_schedule, **kwargs):
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
        self.latent_logits = nn.Parameter(th.tensor([0.0, 1.0, 2.0]))
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _latent(self, batch: int) -> th.distributions.Categorical:
        return th.distributions.Categorical(logits=self.latent_logits.expand(batch, 3))

    def sample_segment(self, obs, deterministic: bool = False):
        dist = self.get_distribution(obs)
        actions = dist.get_actions(deterministic=deterministic)
        latent = self._latent(actions.shape[0])
        tokens = latent.sample()
        return SimpleNamespace(
            actions=actions, log_prob=dist.log_prob(actions) + latent.log_prob(tokens), latent_tokens=tokens
        )

    def evaluate_segment(self, obs, actions, latent_tokens):
        dist = self.get_distribution(obs)
        latent = self._latent(actions.shape[0])
        return SimpleNamespace(log_prob=dist.log_prob(actions) + latent.log_prob(latent_tokens), entropy=dist.entropy())


def test_latent_mode_stores_latent_tokens_and_evaluates_segments():
    model = GRPO(LatentPolicy, make_vec_env(8), **SMALL)
    assert model._latent_mode
    _collect(model)
    buf = model.rollout_buffer
    tokens = buf.extras["latent_tokens"]
    assert tokens.shape == buf.valid.shape and tokens.dtype == np.int64
    assert len(np.unique(tokens[buf.valid])) > 1
    batch = next(buf.get(None))
    with th.no_grad():
        log_prob, _ = model._evaluate(model.policy, batch.observations, batch.actions, batch.extras)
    th.testing.assert_close(log_prob, batch.old_log_prob)
    logits = model.policy.latent_logits.detach().clone()
    model.train()
    assert not th.equal(model.policy.latent_logits, logits)
    assert th.equal(model.ref_policy.latent_logits, logits)


def test_starting_from_a_ppo_checkpoint_makes_it_the_reference(tmp_path):
    from stable_baselines3 import PPO

    ppo = PPO("MultiInputPolicy", make_vec_env(4), n_steps=16, batch_size=16, policy_kwargs=dict(net_arch=[16]))
    ppo.learn(32)
    ppo.save(tmp_path / "ppo")
    model = GRPO("MultiInputPolicy", make_vec_env(4), **SMALL)
    model.set_parameters(str(tmp_path / "ppo.zip"), exact_match=False)
    expected = ppo.policy.state_dict()
    for module in (model.policy, model.ref_policy):
        assert all(th.equal(v, expected[k]) for k, v in module.state_dict().items())
