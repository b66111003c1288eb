"""Frame conversions and segment chaining against hand-computed poses."""

import numpy as np
import pytest

from sb3_worldvln.envs.mavlink.geometry import (
    chain_waypoints,
    enu_to_ned,
    ned_to_enu,
    relative_state,
    scale_actions,
    wrap_angle,
)

PI = np.pi


@pytest.mark.parametrize(
    ("enu", "ned"),
    [
        ((1.0, 2.0, 3.0, 0.0), (2.0, 1.0, -3.0, PI / 2)),  # facing east = NED yaw +90 deg
        ((0.0, 0.0, 0.0, PI / 2), (0.0, 0.0, 0.0, 0.0)),  # facing north
        ((0.0, 0.0, 0.0, PI), (0.0, 0.0, 0.0, -PI / 2)),  # facing west = NED yaw 270 = -90 deg
        ((-4.0, 5.0, 1.5, -PI / 2), (5.0, -4.0, -1.5, PI)),  # facing south
    ],
)
def test_enu_to_ned_hand_cases(enu, ned):
    np.testing.assert_allclose(enu_to_ned(np.array(enu)), ned, atol=1e-12)
    np.testing.assert_allclose(ned_to_enu(np.array(ned)), wrap_angle(np.array(enu)) * [0, 0, 0, 1]
                               + np.array(enu) * [1, 1, 1, 0], atol=1e-12)


def test_round_trip_random():
    rng = np.random.default_rng(0)
    poses = rng.uniform(-10, 10, (100, 4))
    back = ned_to_enu(enu_to_ned(poses))
    np.testing.assert_allclose(back[:, :3], poses[:, :3], atol=1e-12)
    np.testing.assert_allclose(wrap_angle(back[:, 3] - poses[:, 3]), 0.0, atol=1e-12)


def test_chain_facing_north():
    # facing north: forward is +y, left is -x; then a 90 deg left turn faces west (-x)
    out = chain_waypoints(np.array([0.0, 0.0, 1.0, PI / 2]),
                          np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0.5, PI / 2], [1, 0, 0, 0]], float))
    np.testing.assert_allclose(out, [[0, 1, 1, PI / 2], [-1, 1, 1, PI / 2], [-1, 1, 1.5, PI],
                                     [-2, 1, 1.5, PI]], atol=1e-12)


def test_waypoint_translates_then_turns():
    out = chain_waypoints(np.array([10.0, 5.0, 2.0, 0.0]), np.array([[1, 0, 0, PI / 2], [1, 0, 0, 0]], float))
    np.testing.assert_allclose(out, [[11, 5, 2, PI / 2], [11, 6, 2, PI / 2]], atol=1e-12)


def test_chained_targets_in_ned():
    # world start facing east at 2 m; forward 0.5 m per unit -> NED north 0, east 1.0, down -2
    deltas = scale_actions(np.array([[1, 0, 0, 0], [1, 0, 0, 1]], float), 0.5, 15.0)
    ned = enu_to_ned(chain_waypoints(np.array([0.0, 0.0, 2.0, 0.0]), deltas))
    np.testing.assert_allclose(ned[0], [0, 0.5, -2, PI / 2], atol=1e-12)
    # a 15 deg ccw (left) turn from east is NED yaw 90 - 15 = 75 deg
    np.testing.assert_allclose(ned[1], [0, 1.0, -2, np.deg2rad(75)], atol=1e-12)


def test_relative_state_in_start_heading_frame():
    s = relative_state(np.array([10.0, 7.0, 1.0, PI / 2 + 0.5]), np.array([10.0, 5.0, 0.0, PI / 2]), 0.25)
    assert s.dtype == np.float32 and s.shape == (6,)
    np.testing.assert_allclose(s, [2, 0, 1, np.sin(0.5), np.cos(0.5), 0.25], atol=1e-6)


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle(np.array([3 * PI / 2, -3 * PI / 2, 2 * PI, PI])),
                               [-PI / 2, PI / 2, 0, PI], atol=1e-12)
