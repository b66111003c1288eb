"""Task suites and the oracle: exact episodes, fixed split composition, oracle succeeds, hover fails."""

import numpy as np
import pytest

from sb3_worldvln.envs import tasks
from sb3_worldvln.envs.geometry import apply_waypoints, wrap_angle
from sb3_worldvln.envs.oracle import Oracle, expert_rollouts

SCALE = np.array([0.5, 0.5, 0.5, np.deg2rad(15.0)])


def run_oracle(episode, max_segments=20):
    oracle = Oracle(episode.reference, 8, 0.5, np.deg2rad(15.0))
    pose = episode.start.copy()
    for segment in range(max_segments):
        actions = oracle.segment(pose)
        assert actions.shape == (8, 4) and np.all(np.abs(actions) <= 1.0)
        if not actions.any():
            return pose, segment
        pose = apply_waypoints(pose, actions * SCALE)[-1]
    return pose, max_segments


def test_fixed_split_sizes_and_class_counts():
    assert tasks.num_episodes("uavflow", "test") == 273
    counts = {}
    for i in range(273):
        category = tasks.episode_category("uavflow", "test", i)
        counts[category] = counts.get(category, 0) + 1
    assert counts == tasks.UAVFLOW_TEST_COUNTS
    assert tasks.num_episodes("indoor", "test") == 300
    assert tasks.num_episodes("uavflow", "train") is None


def test_episode_is_a_pure_function_of_its_id():
    a = tasks.make_episode("uavflow", "val", 5)
    tasks.make_episode("uavflow", "val", 6)
    b = tasks.make_episode("uavflow", "val", 5)
    assert a.steps == b.steps and a.scene_seed == b.scene_seed
    np.testing.assert_array_equal(a.reference, b.reference)
    assert tasks.make_episode("uavflow", "train", 5).scene_seed != a.scene_seed


def test_splits_never_share_scenes():
    seeds = {split: {tasks.scene_seed_for("uavflow", split, i) for i in range(500)}
             for split in ("train", "val", "test")}
    assert not seeds["train"] & seeds["test"] and not seeds["train"] & seeds["val"]
    assert {s & 3 for s in seeds["test"]} == {2}


@pytest.mark.parametrize("split,episode_id", [("test", 273), ("val", -1), ("bogus", 0)])
def test_bad_episode_ids_and_splits_are_named(split, episode_id):
    with pytest.raises(ValueError, match=str(episode_id) if split != "bogus" else "bogus"):
        tasks.make_episode("uavflow", split, episode_id)


@pytest.mark.parametrize("suite", ["uavflow", "indoor"])
def test_oracle_reaches_every_test_goal_and_hover_fails(suite):
    """Every class and difficulty: the oracle ends exactly at the goal; the start is not a success."""
    seen = set()
    for i in range(tasks.num_episodes(suite, "test")):
        episode = tasks.make_episode(suite, "test", i)
        seen.add(episode.category)
        pose, segments = run_oracle(episode)
        assert segments < 20, (i, episode.category)
        assert np.linalg.norm(pose[:3] - episode.goal[:3]) < 1e-3
        assert abs(wrap_angle(pose[3] - episode.goal[3])) < 1e-3
        start_err = np.linalg.norm(episode.start[:3] - episode.goal[:3])
        start_yaw = np.rad2deg(abs(wrap_angle(episode.start[3] - episode.goal[3])))
        if suite == "uavflow":
            assert start_err > 3.0 or start_yaw > 10.0, (i, episode.category)
        else:
            assert start_err >= 0.5 or start_yaw >= 45.0, (i, episode.category)
    expected = tasks.UAVFLOW_CLASSES if suite == "uavflow" else tasks.INDOOR_DIFFICULTIES
    assert seen == set(expected)


def test_batched_expert_rollouts_equal_each_episode_flown_alone():
    episodes = [tasks.make_episode("uavflow", "val", i) for i in range(12)]
    paths = expert_rollouts([e.reference for e in episodes], np.stack([e.start for e in episodes]), 8, SCALE, 20)
    lengths = set()
    for episode, path in zip(episodes, paths):
        oracle = Oracle(episode.reference, 8, 0.5, np.deg2rad(15.0))
        pose, alone = episode.start.copy(), [episode.start[None]]
        for _ in range(20):
            actions = oracle.segment(pose)
            executed = apply_waypoints(pose, actions.astype(np.float64) * SCALE)
            pose = executed[-1]
            alone.append(executed)
            if not actions.any():
                break
        np.testing.assert_array_equal(path, np.concatenate(alone))
        lengths.add(len(path))
    assert len(lengths) > 1  # episodes stop at different segments while the others fly on


def test_oracle_recovers_from_off_path_poses():
    """DAgger-style: from a pose pushed 2 m off the path, the oracle still gets to the goal."""
    episode = tasks.make_episode("uavflow", "val", 0)
    oracle = Oracle(episode.reference, 8, 0.5, np.deg2rad(15.0))
    pose = episode.start + np.array([1.5, -1.2, 0.8, 0.6])
    for _ in range(30):
        actions = oracle.segment(pose)
        if not actions.any():
            break
        pose = apply_waypoints(pose, actions * SCALE)[-1]
    assert np.linalg.norm(pose[:3] - episode.goal[:3]) < 1e-3


def test_indoor_difficulty_is_the_number_of_motion_types():
    for i in range(40):
        episode = tasks.make_episode("indoor", "val", i)
        n = {"easy": 1, "medium": 2, "hard": 3}[episode.category]
        kinds = [k for k, _ in episode.steps]
        assert len(kinds) == n and len(set(kinds)) == n and set(kinds) <= set(tasks.INDOOR_STEPS)
