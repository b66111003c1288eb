"""Instruction-conditioned highway-env tasks: spaces, exact resets, success rules, frames."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("highway_env")

from sb3_worldvln.envs.highway import (  # noqa: E402
    HIGHWAY_IDS,
    DrivingConfig,
    HighwayInstructEnv,
    ParkingInstructEnv,
    register_highway_envs,
)


def _place(env, position, heading=0.0, speed=None):
    """Teleport the ego (highway-env frame: y towards the right-hand lanes)."""
    ego = env.inner.vehicle
    ego.position = np.asarray(position, dtype=float)
    ego.heading = heading
    if speed is not None:
        ego.speed = speed
    ego.on_state_update()


def _first_episode(env, class_id, start=0):
    for i in range(start, start + 200):
        _, info = env.reset(options={"episode_id": i})
        if info["class_id"] == class_id:
            return i, info
    raise AssertionError(f"no {class_id} episode")


@pytest.fixture(scope="module")
def highway():
    env = HighwayInstructEnv()
    yield env
    env.close()


@pytest.fixture(scope="module")
def parking():
    env = ParkingInstructEnv()
    yield env
    env.close()


def test_import_is_lazy_and_ids_register():
    code = ("import sys, sb3_worldvln.envs.highway as h; h.register_highway_envs(); import gymnasium as gym; "
            "assert all(i in gym.registry for i in h.HIGHWAY_IDS); "
            "print('highway_env' in sys.modules, 'pygame' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_gym_make_and_spaces():
    register_highway_envs()
    assert set(HIGHWAY_IDS) == {"worldvln/HighwayInstruct-v0", "worldvln/ParkingInstruct-v0"}
    env = gym.make("worldvln/ParkingInstruct-v0")
    assert env.unwrapped.supports_exact_reset is True
    assert env.action_space.shape == (8, 2)
    obs, info = env.reset(seed=1)
    assert obs["frames"].shape == (9, 64, 64, 3) and obs["frames"].dtype == np.uint8
    assert obs["instruction"].shape == (48,) and obs["instruction"].dtype == np.int64
    assert obs["state"].shape == (7,) and obs["state"].dtype == np.float32
    assert info["expert_action"].shape == (8, 2)
    assert info["class_id"] in ("park_top", "park_bottom")
    env.close()


@pytest.mark.parametrize("cls", [HighwayInstructEnv, ParkingInstructEnv])
def test_env_checkers(cls):
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = cls(max_segments=2)
    gym_check(env, skip_render_check=True)
    sb3_check(env, warn=True)
    env.close()


@pytest.mark.parametrize("cls", [HighwayInstructEnv, ParkingInstructEnv])
def test_exact_reset_is_bit_for_bit(cls):
    a, b = cls(), cls()
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (2, 8, 2)).astype(np.float32)
    runs = []
    for env in (a, b, a):  # a fresh instance and a reused one reproduce the episode
        obs, info = env.reset(seed=123, options={"episode_id": 7, "split": "val"})
        frames = [obs["frames"]]
        for action in actions:
            obs, *_ = env.step(action)
            frames.append(obs["frames"])
        runs.append((np.stack(frames), obs["state"], info["instruction_text"], info["class_id"]))
    for run in runs[1:]:
        np.testing.assert_array_equal(run[0], runs[0][0])
        np.testing.assert_array_equal(run[1], runs[0][1])
        assert run[2:] == runs[0][2:]
    other, _ = a.reset(options={"episode_id": 8, "split": "val"})
    assert not np.array_equal(other["frames"][0], runs[0][0][0, 0])
    a.close()
    b.close()


def test_no_black_frames_with_dummy_video_driver(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = HighwayInstructEnv()
    obs, _ = env.reset(options={"episode_id": 0})
    obs, *_ = env.step(np.zeros((8, 2), np.float32))
    for frame in obs["frames"]:
        assert frame.std() > 10.0
    # Distinct frames: the recent frames move with the traffic.
    assert not np.array_equal(obs["frames"][1], obs["frames"][-1])
    assert env.inner.enable_auto_render is False
    env.close()


def test_positive_steering_turns_left(highway):
    _first_episode(highway, "keep_lane")
    action = np.zeros((8, 2), np.float32)
    action[:3, 1] = 0.5
    obs, *_ = highway.step(action)
    assert obs["state"][1] > 0.0  # y left of the start
    assert obs["state"][5] > 0.0  # sin of a counter-clockwise heading


def test_lane_change_rule(highway):
    _first_episode(highway, "lane_right")
    lane = highway.inner.road.network.get_lane(highway.target_lane)
    x = highway.inner.vehicle.position[0]
    centre = lane.position(lane.local_coordinates(highway.inner.vehicle.position)[0], 0)
    _place(highway, centre)
    assert highway._evaluate(final=False) == (True, True)
    _place(highway, centre + [0, 0.7])  # 0.7 m off the centre > 0.5 m
    assert highway._evaluate(final=False) == (False, False)
    _place(highway, centre, heading=np.deg2rad(4.0))  # 4 deg > 3 deg
    assert highway._evaluate(final=False) == (False, False)
    _place(highway, [x, centre[1] - 4.0])  # back on the start lane
    assert highway._evaluate(final=False) == (False, False)
    assert highway.distance_to_goal() == pytest.approx(4.0)


def test_overtake_rule(highway):
    _first_episode(highway, "overtake")
    lead, ego = highway.leader, highway.inner.vehicle
    y = ego.position[1]
    _place(highway, [lead.position[0] + lead.LENGTH / 2 + ego.LENGTH / 2 + 0.1, y + 4.0])
    assert highway._evaluate(final=False) == (True, True)
    assert highway.distance_to_goal() == 0.0
    _place(highway, [lead.position[0] + lead.LENGTH / 2 + ego.LENGTH / 2 - 1.0, y + 4.0])
    assert highway._evaluate(final=False) == (False, False)
    assert highway.distance_to_goal() == pytest.approx(1.0)


def test_follow_rule(highway):
    _first_episode(highway, "follow")
    lead, ego = highway.leader, highway.inner.vehicle
    behind = lead.position[0] - (lead.LENGTH + ego.LENGTH) / 2
    _place(highway, [behind - 20.0, lead.position[1]], speed=lead.speed)  # 20 m gap, same speed
    assert highway._evaluate(final=False) == (False, False)  # judged at the end only
    assert highway._evaluate(final=True) == (True, False)
    assert highway.distance_to_goal() == 0.0
    _place(highway, [behind - 20.0, lead.position[1]], speed=lead.speed + 2.0)  # faster than the leader
    assert highway._evaluate(final=True)[0] is False
    _place(highway, [behind - 3.0, lead.position[1]], speed=lead.speed)  # 3 m < max(5 m, 0.5 s x v)
    assert highway._evaluate(final=True)[0] is False
    assert highway.distance_to_goal() == pytest.approx(max(5.0, 0.5 * lead.speed) - 3.0)


def test_keep_lane_and_exit_rules(highway):
    _first_episode(highway, "keep_lane")
    ego = highway.inner.vehicle
    x, y = ego.position
    _place(highway, [x + 10, y + 1.0], speed=20.0)
    highway._after_waypoint()
    assert highway._evaluate(final=True) == (True, False)
    _place(highway, [x + 10, y], speed=10.0)  # too slow (< 15 m/s)
    assert highway._evaluate(final=True)[0] is False
    _place(highway, [x + 20, y + 2.5], speed=20.0)  # drifted more than half a lane away once
    highway._after_waypoint()
    _place(highway, [x + 30, y], speed=20.0)
    assert highway._evaluate(final=True)[0] is False

    _first_episode(highway, "exit")
    exit_lane = highway.inner.road.network.get_lane(("1", "2", 2))
    _place(highway, exit_lane.position(50.0, 0.0))
    assert highway._evaluate(final=False) == (True, True)
    _place(highway, exit_lane.position(50.0, -4.0))  # the through lane beside it
    assert highway._evaluate(final=False) == (False, False)


def test_crash_ends_episode_as_failure(highway):
    _first_episode(highway, "follow")
    lead, ego = highway.leader, highway.inner.vehicle
    _place(highway, [lead.position[0] - ego.LENGTH - 1.0, lead.position[1]], speed=lead.speed + 15.0)
    action = np.zeros((8, 2), np.float32)
    action[:, 0] = 1.0
    _, reward, terminated, truncated, info = highway.step(action)
    assert terminated and not truncated
    assert info["success"] is False and info["metrics"]["collision"] == 1.0
    assert reward < -0.9


def test_expert_changes_lane(highway):
    _first_episode(highway, "lane_left")
    info = {"expert_action": None}
    _, info = highway.reset(options={"episode_id": highway.episode_id})
    for _ in range(highway.config.max_segments):
        assert np.all(np.abs(info["expert_action"]) <= 1.0)
        _, _, terminated, truncated, info = highway.step(info["expert_action"])
        if terminated or truncated:
            break
    assert info["success"] is True


def test_parking_goal_and_rule(parking):
    obs, info = parking.reset(options={"episode_id": 0})
    parking.set_goal("top", 3)
    goal = parking.inner.vehicle.goal
    # Spot 3 of the top row: x = 4 * 2 - 26 m, y = -14 m in highway-env (drawn at the top), nose in.
    np.testing.assert_allclose(goal.position, [-18.0, -14.0])
    assert goal.heading == pytest.approx(-np.pi / 2)
    _place(parking, goal.position, heading=goal.heading, speed=0.0)
    assert parking._evaluate(final=False) == (True, True)
    assert parking.distance_to_goal() == 0.0
    _place(parking, goal.position + [2.0, 0.0], heading=goal.heading, speed=0.0)  # 2 m beside: 0.02 > 0.0144
    assert parking._evaluate(final=False) == (False, False)
    _place(parking, goal.position, heading=goal.heading + np.pi, speed=0.0)  # reversed: 0.04 > 0.0144
    assert parking._evaluate(final=False) == (False, False)
    spots = {parking.reset(options={"episode_id": i})[1]["instruction_text"] for i in range(6)}
    assert len(spots) > 1 and all("row" in s for s in spots)


def test_parking_expert_approaches_spot(parking):
    _, info = parking.reset(options={"episode_id": 1})
    start = info["distance_to_goal"]
    for _ in range(3):
        _, _, terminated, truncated, info = parking.step(info["expert_action"])
        if terminated or truncated:
            break
    assert info["distance_to_goal"] < start - 5.0


def test_open_instructions_and_config_errors():
    env = HighwayInstructEnv(classes=["lane_left", "lane_right"], instructions="open")
    texts = {env.reset(options={"episode_id": i})[1]["instruction_text"] for i in range(8)}
    assert len(texts) > 2
    env.close()
    with pytest.raises(ValueError, match="classes"):
        HighwayInstructEnv(classes=["fly"])
    with pytest.raises(ValueError, match="instructions"):
        HighwayInstructEnv(instructions="poetry")
    with pytest.raises(ValueError, match="steering_range_deg"):
        DrivingConfig(steering_range_deg=90.0)
    with pytest.raises(ValueError, match="simulation_frequency"):
        DrivingConfig(policy_frequency=4.0, simulation_frequency=6.0)
