"""Clamps, geofence and target guard: hand-computed cases and 1,000 adversarial segments."""

import math

import numpy as np
import pytest

from sb3_worldvln.envs.mavlink.geometry import chain_waypoints, enu_to_ned, ned_to_enu, scale_actions
from sb3_worldvln.envs.mavlink.safety import Geofence, SafetyConfig, TargetGuard, clamp_segment


def test_config_errors_name_the_range():
    with pytest.raises(ValueError, match="valid: 0.05 to 15"):
        SafetyConfig(max_speed_m_s=100)
    with pytest.raises(ValueError, match="altitude band"):
        Geofence(min_altitude_m=5, max_altitude_m=2)
    with pytest.raises(ValueError, match="choose one of"):
        SafetyConfig(final_action="crash")
    assert SafetyConfig(geofence={"kind": "box"}).geofence.kind == "box"
    assert SafetyConfig().allow_arming is False and SafetyConfig().enforce_geofence


def test_clamp_per_waypoint_and_segment():
    cfg = SafetyConfig(max_waypoint_horizontal_m=0.5, max_waypoint_vertical_m=0.2, max_waypoint_yaw_deg=10,
                       max_segment_horizontal_m=1.0, max_segment_vertical_m=10, max_segment_yaw_deg=360)
    d, events = clamp_segment(np.array([[3.0, 4.0, 1.0, 1.0], [0.0, 0.3, -1.0, -1.0]]), cfg)
    # (3, 4) -> length 0.5 = (0.3, 0.4); then the 0.5 + 0.3 = 0.8 m segment is under 1.0 m
    np.testing.assert_allclose(d[0], [0.3, 0.4, 0.2, math.radians(10)])
    np.testing.assert_allclose(d[1], [0.0, 0.3, -0.2, -math.radians(10)])
    assert "waypoint_horizontal" in events
    d, events = clamp_segment(np.tile([0.5, 0.0, 0.0, 0.0], (4, 1)), cfg)  # 2 m -> scaled to 1 m
    np.testing.assert_allclose(d[:, 0], 0.25)
    assert events == ["segment_horizontal"]


def test_clamp_non_finite_is_hover_and_wrong_shape_raises():
    d, events = clamp_segment(np.array([[np.nan, 0, 0, 0], [1, 0, 0, 0]]), SafetyConfig())
    assert (d == 0).all() and events == ["non_finite_action"]
    d, _ = clamp_segment(np.array([[np.inf, -np.inf, 0, 0]]), SafetyConfig())
    assert (d == 0).all()
    for shape in [(4,), (8, 3), (0, 4), (2, 8, 4)]:
        with pytest.raises(ValueError, match="shape"):
            clamp_segment(np.zeros(shape), SafetyConfig())


def test_cylinder_and_box_clip():
    cyl = Geofence(radius_m=10, min_altitude_m=1, max_altitude_m=5, margin_m=0.5)
    np.testing.assert_allclose(cyl.clip(np.array([30.0, 40.0, -20.0])), [5.7, 7.6, -4.5])
    np.testing.assert_allclose(cyl.clip(np.array([1.0, 1.0, 0.0])), [1.0, 1.0, -1.5])
    box = Geofence(kind="box", north_range=(-2, 8), east_range=(0, 4), margin_m=0.5)
    np.testing.assert_allclose(box.clip(np.array([100.0, -3.0, -3.0])), [7.5, 0.5, -3.0])
    assert box.contains(np.array([0.0, 1.0, -2.0])) and not box.contains(np.array([0.0, 5.0, -2.0]))


def test_guard_blocks_non_finite_and_clips_outside():
    g = TargetGuard(SafetyConfig())
    assert g(np.array([np.nan, 0, -2, 0])) is None and g.blocked == 1
    sp = np.array([1.0, 1.0, -2.0, 0.3])
    np.testing.assert_array_equal(g(sp), sp)
    out = g(np.array([100.0, 0.0, -2.0, 0.3]))
    np.testing.assert_allclose(out, [9.5, 0.0, -2.0, 0.3]) and g.clipped == 1


@pytest.mark.parametrize("kind", ["cylinder", "box"])
def test_1000_adversarial_segments_never_leave_the_fence(kind):
    """Huge, NaN, inf and random segments aimed outward, chained from the commanded goal exactly as the
    env does: every target and every straight path between consecutive targets stays inside."""
    cfg = SafetyConfig(geofence=Geofence(kind=kind, radius_m=6, north_range=(-5, 5), east_range=(-3, 7),
                                         min_altitude_m=1, max_altitude_m=6))
    fence, guard = cfg.geofence, TargetGuard(cfg)
    rng = np.random.default_rng(0)
    goal = ned_to_enu(np.array([0.0, 1.0, -3.0, 0.0]))
    for i in range(1000):
        kind_of = i % 5
        if kind_of == 0:
            a = rng.normal(0, 1e6, (8, 4))
        elif kind_of == 1:
            a = rng.choice([np.nan, np.inf, -np.inf, 1.0], (8, 4))
        else:  # aimed away from the centre, at full scale
            a = np.tile([1.0, rng.uniform(-1, 1), rng.choice([-1.0, 1.0]), rng.uniform(-0.2, 0.2)], (8, 1))
        deltas, _ = clamp_segment(scale_actions(np.clip(a, -1, 1), 0.5, 15.0), cfg)
        prev = enu_to_ned(goal)
        for t in chain_waypoints(goal, deltas):
            ned = guard(enu_to_ned(t))
            assert ned is not None
            for s in np.linspace(0, 1, 5):
                assert fence.contains(prev[:3] + s * (ned[:3] - prev[:3]), margin=fence.margin_m - 1e-9)
            prev = ned
            goal = ned_to_enu(ned)
    assert guard.clipped > 100
