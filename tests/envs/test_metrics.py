import json
import math

import numpy as np
import pytest

from sb3_worldvln.envs import metrics as m

DEG = math.pi / 180.0


def test_position_error():
    assert m.position_error([1.0, 2.0, 3.0], [4.0, 6.0, 3.0]) == 5.0
    np.testing.assert_allclose(m.position_error(np.zeros((2, 3)), [[0, 0, 1], [0, 2, 0]]), [1.0, 2.0])


@pytest.mark.parametrize(
    ("final", "goal", "expected"),
    [
        (math.pi - 0.1, -math.pi + 0.1, 0.2),  # across the +-pi seam: 0.2, not 2 pi - 0.2
        (math.pi, -math.pi, 0.0),
        (0.0, math.pi, math.pi),
        (0.0, -math.pi, math.pi),
        (3 * math.pi / 2, 0.0, math.pi / 2),
        (-0.25, 0.25, 0.5),
        (4 * math.pi + 0.3, 0.0, 0.3),
    ],
)
def test_yaw_error_wraps_to_0_pi(final, goal, expected):
    assert m.yaw_error(final, goal) == pytest.approx(expected, abs=1e-12)


def test_yaw_error_is_exact_in_range():
    # An in-range difference must not be perturbed by the wrap, or 10 degrees would not pass <= 10.
    assert m.yaw_error(10 * DEG, 0.0) == m.UAVFLOW_MAX_YAW_ERROR_RAD
    assert m.yaw_error(-45 * DEG, 0.0) == m.INDOOR_MAX_YAW_ERROR_RAD


def test_uavflow_success_boundaries_inclusive():
    assert m.uavflow_success(3.0, 10 * DEG)
    assert m.uavflow_success(0.0, 0.0)
    assert not m.uavflow_success(3.0 + 1e-9, 0.0)
    assert not m.uavflow_success(0.0, 10 * DEG + 1e-9)


def test_success_within_inclusive():
    assert m.success_within(1.0, 1.0)
    assert not m.success_within(1.0 + 1e-9, 1.0)


def test_indoor_success_boundaries_strict():
    assert not m.indoor_success(0.5, 0.0)
    assert not m.indoor_success(0.0, 45 * DEG)
    assert m.indoor_success(0.5 - 1e-9, 45 * DEG - 1e-9)


def test_dtw_hand_computed_1d():
    # R = [0, 1, 2], Q = [0, 2]; cost |r - q| rows r, columns q: [[0, 2], [1, 1], [2, 0]].
    # Accumulated: row 0: 0, 2; row 1: 1, 1 + min(0, 2, 1) = 1; row 2: 3, 0 + min(1, 1, 3) = 1.
    assert m.dtw(np.array([[0.0], [1.0], [2.0]]), np.array([[0.0], [2.0]])) == pytest.approx(1.0)


def test_dtw_hand_computed_2d_and_ndtw():
    # R = (0,0), (3,0), (6,0); Q = (0,4), (6,4). Cost: [[4, sqrt 52], [5, 5], [sqrt 52, 4]].
    # Accumulated: row 0: 4, 4 + 7.21; row 1: 9, 5 + min(4, 11.21, 9) = 9; row 2: 16.21, 4 + 9 = 13.
    ref = np.array([[0.0, 0, 0], [3, 0, 0], [6, 0, 0]])
    query = np.array([[0.0, 4, 0], [6, 4, 0]])
    assert m.dtw(ref, query) == pytest.approx(13.0)
    assert m.ndtw(ref, query) == pytest.approx(math.exp(-13.0 / (3 * 3.0)))
    assert m.ndtw(ref, query, d_th=1.0) == pytest.approx(math.exp(-13.0 / 3))
    assert m.ndtw(ref, ref) == 1.0


def test_dtw_symmetric_and_custom_distance():
    a = np.array([[0.0], [1.0], [5.0], [5.0]])
    b = np.array([[0.0], [4.0], [6.0]])
    assert m.dtw(a, b) == pytest.approx(m.dtw(b, a))
    # Yaws -3.1 and 3.1 are 2 pi - 6.2 apart, not 6.2.
    assert m.dtw(np.array([[3.1]]), np.array([[-3.1]]), m.angle_distances) == pytest.approx(2 * math.pi - 6.2)


def test_dtw_rejects_bad_shapes():
    with pytest.raises(ValueError, match="reference must be a non-empty"):
        m.dtw(np.zeros((0, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="dims per point"):
        m.dtw(np.zeros((2, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="NaN or inf"):
        m.dtw(np.full((2, 3), np.nan), np.zeros((2, 3)))


def test_sdtw():
    assert m.sdtw(True, 0.7) == 0.7
    assert m.sdtw(False, 0.7) == 0.0


def _poses(rows):
    return np.array(rows, dtype=np.float64)


def test_weighted_ndtw_hand_computed():
    # Reference: 2 m forward in 1 m steps, then a 90 degree left turn: L_pos = 2, L_yaw = pi / 2.
    ref = _poses([[0, 0, 0, 0], [1, 0, 0, 0], [2, 0, 0, 0], [2, 0, 0, math.pi / 2]])
    query = _poses([[0, 0, 0, 0], [2, 0, 0, math.pi / 2]])
    # DTW_pos: R x = [0, 1, 2, 2], Q x = [0, 2]; cost [[0, 2], [1, 1], [2, 0], [2, 0]];
    # accumulated last column 2, 1, 1, 1 -> DTW_pos = 1.
    # DTW_yaw: R = [0, 0, 0, pi/2], Q = [0, pi/2]; r0..r2 pair with q0 (0), r3 with q1 (0) -> 0.
    out = m.weighted_ndtw(ref, query)
    w = (2 / 2.2) / (2 / 2.2 + math.pi / 2)
    assert out["w_pos"] == pytest.approx(w)
    assert out["ndtw_pos"] == pytest.approx(math.exp(-1 / 2))
    assert out["ndtw_yaw"] == pytest.approx(1.0)
    assert out["ndtw_weighted"] == pytest.approx(w * math.exp(-0.5) + (1 - w))


def test_weighted_ndtw_pure_rotation_reference():
    # L_pos = 0: the position term has zero weight (the formula's limit), no division by zero.
    ref = _poses([[0, 0, 0, 0], [0, 0, 0, math.pi / 4], [0, 0, 0, math.pi / 2]])
    drifted = ref + np.array([1.0, 0, 0, 0])
    out = m.weighted_ndtw(ref, drifted)
    assert out["w_pos"] == 0.0 and out["ndtw_pos"] == 0.0
    assert out["ndtw_weighted"] == out["ndtw_yaw"] == 1.0
    assert m.weighted_ndtw(ref, ref)["ndtw_pos"] == 1.0


def test_weighted_ndtw_pure_translation_and_hover():
    ref = _poses([[0, 0, 0, 0], [1, 0, 0, 0]])
    turned = ref + np.array([0, 0, 0, 0.5])
    out = m.weighted_ndtw(ref, turned)
    assert out["w_pos"] == 1.0 and out["ndtw_yaw"] == 0.0
    assert out["ndtw_weighted"] == out["ndtw_pos"] == 1.0
    hover = _poses([[0, 0, 0, 0], [0, 0, 0, 0]])
    expected = {"ndtw_weighted": 1.0, "ndtw_pos": 1.0, "ndtw_yaw": 1.0, "w_pos": 0.5}
    assert m.weighted_ndtw(hover, hover) == expected


def test_episode_metrics_uavflow_at_threshold():
    goal = np.array([10.0, 0.0, 5.0, 0.0])
    ref = _poses([[0, 0, 5, 0], [5, 0, 5, 0], [10, 0, 5, 0]])
    # Final pose exactly 3.0 m and 10 degrees off: a UAV-Flow success, not within 1 m.
    traj = _poses([[0, 0, 5, 0], [5, 0, 5, 0], [10, 3, 5, 10 * DEG]])
    out = m.episode_metrics(traj, ref, goal, "uavflow")
    assert out["position_error"] == out["ne"] == 3.0
    assert out["yaw_error_deg"] == pytest.approx(10.0)
    assert out["success"] is True and out["success_1m"] is False
    assert out["position_ok"] is True and out["yaw_ok"] is True
    # DTW: pairs (0,0), (1,1), (2,2) cost 0 + 0 + 3 -> nDTW = exp(-3 / (3 * 3)).
    assert out["ndtw"] == pytest.approx(math.exp(-1 / 3))
    assert out["sdtw"] == out["ndtw"]
    assert "ndtw_weighted" not in out
    json.dumps(out)
    assert all(type(v) in (float, bool) for v in out.values())


def test_episode_metrics_indoor():
    goal = np.array([2.0, 0.0, 1.0, math.pi / 2])
    ref = _poses([[0, 0, 1, 0], [1, 0, 1, 0], [2, 0, 1, 0], [2, 0, 1, math.pi / 2]])
    traj = _poses([[0, 0, 1, 0], [2, 0, 1, math.pi / 2]])
    out = m.episode_metrics(traj, ref, goal, "indoor")
    assert out["success"] is True and out["position_error"] == 0.0
    assert out["ndtw_weighted"] == pytest.approx(m.weighted_ndtw(ref, traj)["ndtw_weighted"])
    json.dumps(out)
    # 0.5 m off fails the strict indoor rule but passes UAV-Flow's.
    off = traj + np.array([0, 0.5, 0, 0])
    assert m.episode_metrics(off, ref, goal, "indoor")["success"] is False
    assert m.episode_metrics(off, ref, goal, "uavflow")["success"] is True
    assert m.episode_metrics(off, ref, goal, "indoor")["success_1m"] is True


@pytest.mark.parametrize("suite, pos, yaw_deg, parts", [
    ("uavflow", 2.0, 20.0, (True, False)),   # in place, facing wrong: the yaw half is missed
    ("uavflow", 3.5, 5.0, (False, True)),
    ("uavflow", 3.0, 10.0, (True, True)),    # both bounds inclusive
    ("indoor", 0.5, 10.0, (False, True)),    # both bounds strict
    ("indoor", 0.2, 45.0, (True, False)),
])
def test_success_parts_say_which_half_of_the_rule_an_episode_missed(suite, pos, yaw_deg, parts):
    assert m.success_parts(pos, yaw_deg * DEG, suite) == parts
    goal = np.array([0.0, 0.0, 5.0, 0.0])
    final = [pos, 0.0, 5.0, yaw_deg * DEG]
    out = m.episode_metrics(_poses([[0, 0, 5, 0], final]), _poses([[0, 0, 5, 0], [0, 0, 5, 0]]), goal, suite)
    assert (out["position_ok"], out["yaw_ok"]) == parts and out["success"] is all(parts)


def test_success_parts_reject_an_unknown_suite():
    with pytest.raises(ValueError, match="suite='outdoor'"):
        m.success_parts(0.0, 0.0, "outdoor")


def test_episode_metrics_validation():
    ref = _poses([[0, 0, 0, 0]])
    with pytest.raises(ValueError, match="suite='outdoor'"):
        m.episode_metrics(ref, ref, np.zeros(4), "outdoor")
    with pytest.raises(ValueError, match=r"trajectory must be \(N, 4\) poses"):
        m.episode_metrics(np.zeros((3, 3)), ref, np.zeros(4), "uavflow")
    with pytest.raises(ValueError, match="goal must be a finite"):
        m.episode_metrics(ref, ref, np.zeros(3), "uavflow")


def _episode(cls, success, success_1m, ne, ndtw):
    return {"class_id": cls, "success": success, "success_1m": success_1m, "ne": ne, "ndtw": ndtw,
            "sdtw": ndtw if success else 0.0}


def test_aggregate_per_class_overall_and_group_mean():
    eps = [
        _episode("turn", True, True, 0.5, 0.9),
        _episode("turn", False, False, 4.5, 0.3),
        _episode("approach", True, False, 2.0, 0.6),
        _episode("approach", True, True, 1.0, 0.8),
        _episode("approach", True, False, 3.0, 0.4),
        _episode("approach", False, False, 6.0, 0.1),
    ]
    out = m.aggregate(eps, "class_id")
    assert list(out["groups"]) == ["approach", "turn"]
    assert out["groups"]["turn"] == {"n": 2, "sr": 50.0, "sr_1m": 50.0, "ne": 2.5, "ndtw": 0.6,
                                     "sdtw": 0.45}
    approach = out["groups"]["approach"]
    assert approach["sr"] == 75.0 and approach["sr_1m"] == 25.0 and approach["ne"] == 3.0
    # Overall weighs episodes: 4 of 6 succeed; the group mean weighs classes: (75 + 50) / 2.
    assert out["overall"]["n"] == 6 and out["overall"]["sr"] == pytest.approx(400 / 6)
    assert out["group_mean"]["n"] == 2 and out["group_mean"]["sr"] == pytest.approx(62.5)
    assert out["group_mean"]["ndtw"] == pytest.approx((0.475 + 0.6) / 2)
    assert "position_ok" not in out["overall"]  # only where every episode has the field
    json.dumps(out)
    halves = [dict(ep, position_ok=p, yaw_ok=y) for ep, p, y in
              zip(eps, (True, True, True, True, True, False), (True, False, True, True, True, False))]
    out = m.aggregate(halves, "class_id")
    assert (out["groups"]["turn"]["position_ok"], out["groups"]["turn"]["yaw_ok"]) == (100.0, 50.0)
    assert (out["groups"]["approach"]["position_ok"], out["groups"]["approach"]["yaw_ok"]) == (75.0, 75.0)
    assert out["overall"]["yaw_ok"] == pytest.approx(400 / 6)


def test_aggregate_without_key_and_errors():
    eps = [_episode("turn", True, True, 1.0, 1.0)]
    out = m.aggregate(eps)
    assert out["groups"] == {} and out["overall"]["sr"] == 100.0
    with pytest.raises(ValueError, match="at least one episode"):
        m.aggregate([])
    with pytest.raises(ValueError, match="has no 'difficulty'"):
        m.aggregate(eps, "difficulty")
    with pytest.raises(ValueError, match="needs 'success'"):
        m.aggregate([{"class_id": "turn", "ne": 1.0}], "class_id")
