"""Frames, waypoint integration and path builders against hand-computed cases."""

import numpy as np

from sb3_worldvln.envs import geometry as g


def test_waypoints_translate_in_the_body_frame_then_turn():
    # Facing +y (yaw 90 deg): 1 m forward goes to +y, then turn 90 deg left to face -x;
    # the next 1 m forward goes to -x.
    poses = g.apply_waypoints([0, 0, 1, np.pi / 2], [[1, 0, 0, np.pi / 2], [1, 0, 0.5, 0]])
    np.testing.assert_allclose(poses[0], [0, 1, 1, np.pi], atol=1e-12)
    np.testing.assert_allclose(poses[1], [-1, 1, 1.5, np.pi], atol=1e-12)


def test_body_delta_inverts_apply_waypoints():
    rng = np.random.default_rng(0)
    pose = np.array([3.0, -2.0, 4.0, 2.5])
    delta = rng.uniform(-0.5, 0.5, 4)
    after = g.apply_waypoints(pose, delta[None])[0]
    np.testing.assert_allclose(g.body_delta(pose, after[None])[0], delta, atol=1e-12)


def test_local_frame_round_trip_and_values():
    origin = np.array([10.0, 5.0, 2.0, np.pi / 2])
    # A point 1 m north of the origin is 1 m straight ahead in the origin's frame.
    np.testing.assert_allclose(g.to_local([10, 6, 2, np.pi / 2], origin), [1, 0, 0, 0], atol=1e-12)
    pts = np.array([[1.0, 2.0, 3.0, 0.4], [-4.0, 0.5, 1.0, -2.0]])
    np.testing.assert_allclose(g.from_local(g.to_local(pts, origin), origin), pts, atol=1e-12)


def test_wrap_angle_range():
    np.testing.assert_allclose(g.wrap_angle([np.pi, -np.pi, 3 * np.pi / 2, 0.1]), [-np.pi, -np.pi, -np.pi / 2, 0.1])


def test_paths_are_dense_and_keep_the_sweep_direction():
    right = g.rotation_path([0, 0, 1, 0], -np.pi)  # 180 deg to the right, not the left
    assert right[-1, 3] == -np.pi and np.all(np.diff(right[:, 3]) < 0)
    line = g.line_path([0, 0, 0], [3, 4, 0])
    assert np.isclose(g.path_length(line), 5.0)
    assert np.max(np.linalg.norm(np.diff(line[:, :3], axis=0), axis=1)) <= g.PATH_SPACING_M + 1e-9
    arc = g.arc_path([0, 0], 2.0, 0.0, np.pi, 1.0, 1.0)
    np.testing.assert_allclose(arc[-1, :3], [-2, 0, 1], atol=1e-9)
    np.testing.assert_allclose(arc[0, 3], np.pi)  # facing the centre from (2, 0)
    joined = g.concat_paths(g.rotation_path([0, 0, 0, 3.0], 0.5), g.line_path([0, 0, 0], [1, 0, 0], -2.7, 0.0))
    assert np.all(np.abs(np.diff(joined[:, 3])) < 0.1)  # unwrapped onto the previous end (3.5 ~ -2.78)
