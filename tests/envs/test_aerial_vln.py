"""AerialVLNEnv: env checkers, exact resets, stop / truncation rules, rewards, bad input."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import sb3_worldvln  # noqa: F401  (registers the ids)
from sb3_worldvln.envs import tasks
from sb3_worldvln.envs.aerial_vln import AerialVLNEnv

SMALL = {"height": 32, "width": 32}


@pytest.fixture(params=["uavflow", "indoor"])
def env(request):
    return AerialVLNEnv(suite=request.param, **SMALL)


def test_registered_ids_make_the_env():
    for env_id, suite in (("worldvln/UAVFlow-v0", "uavflow"), ("worldvln/IndoorUAV-v0", "indoor")):
        env = gym.make(env_id, **SMALL)
        assert env.unwrapped.config.suite == suite


def test_env_checkers_pass(env):
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=False)


def test_spaces(env):
    obs, info = env.reset(seed=0)
    assert obs["frames"].shape == (9, 32, 32, 3) and obs["frames"].dtype == np.uint8
    assert obs["instruction"].dtype == np.int64 and obs["instruction"].max() < 4096 and obs["instruction"][0] > 0
    np.testing.assert_allclose(obs["state"], [0, 0, 0, 0, 1, 0], atol=1e-6)
    assert env.action_space.shape == (8, 4)
    assert info["expert_action"].shape == (8, 4)
    # Start-of-episode padding: every history slot holds the first frame.
    assert all(np.array_equal(obs["frames"][0], f) for f in obs["frames"])


def test_exact_reset_reproduces_everything(env):
    a, info_a = env.reset(seed=3, options={"episode_id": 7, "split": "val"})
    step_a = env.step(info_a["expert_action"])
    env.reset(seed=5, options={"episode_id": 11, "split": "val"})
    b, info_b = env.reset(seed=99, options={"episode_id": 7, "split": "val"})
    step_b = env.step(info_b["expert_action"])
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
        np.testing.assert_array_equal(step_a[0][k], step_b[0][k])
    assert step_a[1] == step_b[1] and info_a["instruction_text"] == info_b["instruction_text"]


def test_seeded_reset_without_episode_id_is_deterministic(env):
    a, ia = env.reset(seed=42)
    b, ib = env.reset(seed=42)
    assert ia["episode_id"] == ib["episode_id"] and ia["split"] == "train"
    np.testing.assert_array_equal(a["frames"], b["frames"])


def test_oracle_succeeds_and_rewards_add_up():
    """Reward = 0.2/m of distance progress + 0.3/rad of yaw progress - 0.01 per segment + 1 on success."""
    env = AerialVLNEnv(**SMALL)
    obs, info = env.reset(options={"episode_id": 0, "split": "val"})
    d0, y0 = info["distance_to_goal"], info["yaw_error"]
    total, n = 0.0, 0
    while True:
        obs, reward, terminated, truncated, info = env.step(info["expert_action"])
        total += reward
        n += 1
        if terminated or truncated:
            break
    assert terminated and not truncated and info["success"] and info["is_success"]
    assert info["metrics"]["position_error"] < 1e-3
    assert total == pytest.approx(0.2 * d0 + 0.3 * y0 - 0.01 * n + 1.0, abs=1e-4)
    assert info["trajectory"].shape == (1 + 8 * n, 4)
    np.testing.assert_allclose(info["trajectory"][0], 0.0, atol=1e-6)  # start frame is the origin


def test_hover_stops_at_once_and_fails(env):
    env.reset(options={"episode_id": 0, "split": "val"})
    _, reward, terminated, truncated, info = env.step(np.zeros((8, 4), np.float32))
    assert terminated and not truncated and not info["success"]
    assert reward == pytest.approx(-0.01)


def test_small_motions_stop_but_slightly_larger_do_not():
    env = AerialVLNEnv(**SMALL)
    env.reset(options={"episode_id": 1, "split": "val"})
    below = np.zeros((8, 4), np.float32)
    below[:, 0] = 0.025 / 0.5  # 2.5 cm forward per waypoint
    below[:, 3] = 0.9 / 15.0  # 0.9 degrees
    assert env.step(below)[2]
    env.reset(options={"episode_id": 1, "split": "val"})
    above = below.copy()
    above[3, 0] = 0.04 / 0.5  # one waypoint of 4 cm
    assert not env.step(above)[2]


def test_truncation_after_max_segments():
    env = AerialVLNEnv(max_segments=3, **SMALL)
    env.reset(options={"episode_id": 0, "split": "val"})
    forward = np.zeros((8, 4), np.float32)
    forward[:, 3] = 1.0
    flags = [env.step(forward)[2:4] for _ in range(3)]
    assert flags[:2] == [(False, False)] * 2 and flags[2] == (False, True)


def test_frame_history_keeps_the_first_frame_and_the_latest():
    env = AerialVLNEnv(context_frames=4, **SMALL)
    obs0, _ = env.reset(options={"episode_id": 2, "split": "val"})
    turn = np.zeros((8, 4), np.float32)
    turn[:, 3] = 1.0
    obs1, *_ = env.step(turn)
    assert obs1["frames"].shape == (5, 32, 32, 3)
    np.testing.assert_array_equal(obs1["frames"][0], obs0["frames"][0])
    assert not np.array_equal(obs1["frames"][-1], obs0["frames"][0])


@pytest.mark.parametrize("bad,match", [
    (np.full((8, 4), np.nan, np.float32), "NaN"),
    (np.full((8, 4), np.inf, np.float32), "NaN or inf"),
    (np.zeros((7, 4), np.float32), "shape"),
    (np.zeros((8, 3), np.float32), "shape"),
])
def test_bad_actions_raise_and_change_nothing(bad, match):
    env = AerialVLNEnv(**SMALL)
    obs, _ = env.reset(options={"episode_id": 0, "split": "val"})
    with pytest.raises(ValueError, match=match):
        env.step(bad)
    _, _, terminated, _, info = env.step(np.zeros((8, 4), np.float32))
    assert terminated and info["metrics"]["position_error"] == pytest.approx(info["distance_to_goal"])
    np.testing.assert_allclose(info["trajectory"][-1], 0.0, atol=1e-6)  # never moved


@pytest.mark.parametrize("kwargs,match", [
    ({"height": 8}, "height"), ({"segment_len": 0}, "segment_len"), ({"suite": "mars"}, "suite"),
    ({"split": "dev"}, "split"), ({"resolution": 64}, "unknown env arguments"),
])
def test_bad_config_is_named(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        AerialVLNEnv(**kwargs)


def test_bad_reset_options_are_named():
    env = AerialVLNEnv(**SMALL)
    with pytest.raises(ValueError, match="273"):
        env.reset(options={"episode_id": 273, "split": "test"})
    with pytest.raises(ValueError, match="episode_id"):
        env.reset(options={"split": "test"})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"episode": 3})


def test_render_shows_frame_beside_map():
    env = AerialVLNEnv(render_mode="rgb_array", **SMALL)
    env.reset(options={"episode_id": 0, "split": "val"})
    picture = env.render()
    assert picture.shape == (256, 512, 3) and picture.dtype == np.uint8 and picture.std() > 5


def test_custom_resolution_and_segment_length():
    env = AerialVLNEnv(height=24, width=40, segment_len=4, context_frames=2)
    obs, info = env.reset(seed=1)
    assert obs["frames"].shape == (3, 24, 40, 3) and info["expert_action"].shape == (4, 4)
    obs, *_ = env.step(info["expert_action"])
    assert obs["state"][-1] == pytest.approx(1 / 20)


def test_user_instruction_file_through_reset_options(tmp_path):
    good = tmp_path / "mine.yaml"
    good.write_text("rotate: ['Spin {angle} to your {direction}, please.']\n")
    env = AerialVLNEnv(**SMALL)
    rotate_id = next(i for i in range(139) if tasks.episode_category("uavflow", "val", i) == "rotate")
    _, info = env.reset(options={"episode_id": rotate_id, "split": "val", "instructions": str(good)})
    assert info["instruction_text"].startswith("Spin ") and "degrees to your" in info["instruction_text"]
    _, fixed = env.reset(options={"episode_id": rotate_id, "split": "val"})
    assert fixed["instruction_text"].startswith("Rotate in place")
    bad = tmp_path / "bad.yaml"
    bad.write_text("rotate: ['Spin {angle} to the {side}.']\n")
    with pytest.raises(ValueError, match="side"):
        env.reset(options={"episode_id": rotate_id, "split": "val", "instructions": str(bad)})
