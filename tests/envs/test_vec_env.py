"""AerialVLNVecEnv: equal to DummyVecEnv over the single env, and the SB3 VecEnv contract."""

import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_worldvln
from sb3_worldvln.envs.aerial_vln import AerialVLNEnv
from sb3_worldvln.envs.vec_env import AerialVLNVecEnv

SMALL = {"height": 24, "width": 24, "max_segments": 4}
_COMPARED_INFO_KEYS = ("episode_id", "split", "class_id", "instruction_text", "expert_action", "success",
                       "metrics", "trajectory", "TimeLimit.truncated", "distance_to_goal")


def _assert_same_infos(a, b):
    for key in _COMPARED_INFO_KEYS:
        assert (key in a) == (key in b), key
        if key in a:
            if isinstance(a[key], np.ndarray):
                np.testing.assert_allclose(a[key], b[key], atol=1e-6, err_msg=key)
            else:
                assert a[key] == pytest.approx(b[key]), key
    if "terminal_observation" in a:
        for k in a["terminal_observation"]:
            np.testing.assert_array_equal(a["terminal_observation"][k], b["terminal_observation"][k])


def test_same_as_dummy_vec_env_for_the_same_seeds_and_actions():
    n = 3
    batched = AerialVLNVecEnv(n, **SMALL)
    dummy = DummyVecEnv([lambda: AerialVLNEnv(**SMALL) for _ in range(n)])
    batched.seed(11)
    dummy.seed(11)
    obs_b, obs_d = batched.reset(), dummy.reset()
    rng = np.random.default_rng(0)
    infos_b = batched.reset_infos
    dones_seen = 0
    for step in range(10):
        for k in obs_b:
            np.testing.assert_array_equal(obs_b[k], obs_d[k], err_msg=f"{k} at step {step}")
        # Mix oracle and random actions so both stops, truncations and auto-resets happen.
        experts = np.stack([info["expert_action"] for info in infos_b])
        random = rng.uniform(-1, 1, (n, 8, 4))
        actions = np.where(rng.random((n, 1, 1)) < 0.5, experts, random).astype(np.float32)
        obs_b, rew_b, done_b, infos_b = batched.step(actions)
        obs_d, rew_d, done_d, infos_d = dummy.step(actions)
        np.testing.assert_allclose(rew_b, rew_d, atol=1e-6)
        np.testing.assert_array_equal(done_b, done_d)
        for a, b in zip(infos_b, infos_d):
            _assert_same_infos(a, b)
        for i in np.flatnonzero(done_b):
            _assert_same_infos(batched.reset_infos[i], dummy.reset_infos[i])
        dones_seen += int(done_b.sum())
    assert dones_seen >= 3


def test_auto_reset_contract():
    env = AerialVLNVecEnv(2, **SMALL)
    env.set_options({"episode_id": 0, "split": "val"})
    obs = env.reset()
    np.testing.assert_array_equal(obs["frames"][0], obs["frames"][1])  # same episode in both
    actions = np.zeros((2, 8, 4), np.float32)
    actions[1] = env.reset_infos[1]["expert_action"]
    obs, rewards, dones, infos = env.step(actions)
    assert dones[0] and not dones[1]
    assert infos[0]["TimeLimit.truncated"] is False and not infos[0]["success"]
    assert infos[0]["episode"]["l"] == 1 and infos[0]["episode"]["r"] == pytest.approx(rewards[0])
    terminal = infos[0]["terminal_observation"]
    assert terminal["state"][-1] == pytest.approx(1 / 4)  # the finished episode's last state
    assert obs["state"][0][-1] == 0.0  # already the next episode's first observation
    assert env.reset_infos[0]["split"] == "train"  # options are used once; auto-resets draw train ids


def test_truncation_is_flagged():
    env = AerialVLNVecEnv(1, **SMALL)
    env.reset()
    spin = np.zeros((1, 8, 4), np.float32)
    spin[..., 3] = 1.0
    for _ in range(4):
        _, _, dones, infos = env.step(spin)
    assert dones[0] and infos[0]["TimeLimit.truncated"] is True


def test_set_options_per_env_and_get_attr_env_method():
    env = AerialVLNVecEnv(3, **SMALL)
    env.set_options([{"episode_id": i, "split": "test"} for i in (4, 5, 4)])
    obs = env.reset()
    ids = [e.episode_id for e in env.env_method("get_episode")]
    assert ids == [4, 5, 4]
    np.testing.assert_array_equal(obs["frames"][0], obs["frames"][2])
    assert env.get_attr("supports_exact_reset") == [True] * 3
    assert env.get_attr("config")[0].height == 24
    with pytest.raises(AttributeError, match="valid"):
        env.get_attr("nope")
    assert env.get_images()[0].shape == (256, 512, 3)


def test_bad_actions_raise_before_anything_runs():
    env = AerialVLNVecEnv(2, **SMALL)
    obs = env.reset()
    bad = np.zeros((2, 8, 4), np.float32)
    bad[1, 3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 8, 4), np.float32))
    np.testing.assert_array_equal(env.core.observations()["state"], obs["state"])


def test_make_vec_env_kinds():
    for kind, cls in (("batched", AerialVLNVecEnv), ("dummy", DummyVecEnv)):
        venv = sb3_worldvln.make_vec_env("worldvln/IndoorUAV-v0", n_envs=2, seed=0, vec_env_cls=kind,
                                         env_kwargs=SMALL)
        assert isinstance(venv, cls)
        assert venv.reset()["frames"].shape == (2, 9, 24, 24, 3)
    with pytest.raises(ValueError, match="vec_env_cls"):
        sb3_worldvln.make_vec_env("worldvln/UAVFlow-v0", vec_env_cls="threads")
    with pytest.raises(ValueError, match="unknown env id"):
        sb3_worldvln.make_vec_env("worldvln/Mars-v0")
    with pytest.raises(ValueError, match=r"n_actors=3 must be an integer >= 1 that divides n_envs=4"):
        sb3_worldvln.make_vec_env("worldvln/UAVFlow-v0", n_envs=4, vec_env_cls="ray", n_actors=3)
    with pytest.raises(ValueError, match="n_actors=2 and ray_kwargs=None need vec_env_cls='ray', not 'batched'"):
        sb3_worldvln.make_vec_env("worldvln/UAVFlow-v0", n_envs=4, n_actors=2)
