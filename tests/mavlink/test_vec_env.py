"""MAVLinkVecEnv closed loop: policy -> env -> UDP -> simulated vehicle -> simulated camera -> policy."""

import json
import time

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sb3_worldvln.envs.mavlink.camera import CameraError, OpenCVCamera, SimulatedCamera
from sb3_worldvln.envs.mavlink.link import CommandError
from sb3_worldvln.envs.mavlink.safety import Geofence, SafetyConfig
from sb3_worldvln.envs.mavlink.vec_env import MAVLinkEnvConfig, MAVLinkVecEnv, OperatorRequired, VehicleParked


class PoseColourRenderer:
    """Stands in for the ray caster: the frame's colour encodes the pose it was rendered at."""

    def __init__(self, size=32):
        self.size = size

    def render_scene(self, scene, poses):
        frame = np.zeros((len(poses), self.size, self.size, 3), np.uint8)
        frame[..., 0] = np.clip(poses[:, 0, None, None] * 20 + 100, 0, 255)
        return frame


def _env(sim, tmp_path, *, renderer=None, scene=None, go_ahead=True, port=None, **kw):
    safety = kw.pop("safety", SafetyConfig(allow_arming=True, max_speed_m_s=3.0, max_accel_m_s2=6.0,
                                           max_yaw_rate_deg_s=180.0))
    cfg = MAVLinkEnvConfig(connect=[f"udpout://127.0.0.1:{port or sim.port}"], height=32, width=32,
                           segment_len=kw.pop("segment_len", 4), context_frames=kw.pop("context_frames", 3),
                           max_segments=kw.pop("max_segments", 4), log_dir=str(tmp_path / "logs"), safety=safety,
                           instruction="fly forward 2 meters", **kw)
    renderer = renderer or PoseColourRenderer()
    cams = [lambda pose_fn: SimulatedCamera(pose_fn, 32, 32, scene=scene or object(), renderer=renderer)]
    return MAVLinkVecEnv(cfg, cams, go_ahead=(lambda i, m: True) if go_ahead is True else go_ahead)


def _forward(n=1, k=4, yaw=0.0):
    a = np.zeros((n, k, 4), np.float32)
    a[..., 0] = 1.0
    a[..., 3] = yaw
    return a


def test_closed_loop_episode_and_flight_log(make_sim, tmp_path):
    sim = make_sim()
    env = _env(sim, tmp_path)
    try:
        obs = env.reset()
        assert obs["frames"].shape == (1, 4, 32, 32, 3) and obs["frames"].dtype == np.uint8
        assert obs["instruction"].dtype == np.int64 and obs["instruction"][0, :4].all()
        np.testing.assert_allclose(obs["state"][0], [0, 0, 0, 0, 1, 0], atol=0.15)
        # scripted policy: forward (4 x 0.5 m) until 1.5 m from the start, then the stop segment
        infos, dones = [], [False]
        for _ in range(4):
            action = _forward() if obs["state"][0, 0] < 1.5 else np.zeros((1, 4, 4), np.float32)
            obs, rewards, dones, infos = env.step(action)
            if dones[0]:
                break
        assert dones[0] and infos[0]["end_reason"] == "stop"
        traj = infos[0]["trajectory"]
        # the sim starts facing north (NED yaw 0 = world yaw pi/2): forward is world +y
        np.testing.assert_allclose(traj[0][3], np.pi / 2, atol=0.05)
        assert 1.5 < traj[-1][1] - traj[0][1] < 2.5 and abs(traj[-1][0] - traj[0][0]) < 0.2
        assert infos[0]["terminal_observation"]["frames"][-1, 0, 0, 0] > obs["frames"][0, 0, 0, 0, 0] - 1
    finally:
        env.close()
    lines = [json.loads(x) for x in (tmp_path / "logs/vehicle0/episode00000/events.jsonl").read_text().splitlines()]
    kinds = {x["kind"] for x in lines}
    assert {"episode_start", "action", "target", "telemetry", "episode_end"} <= kinds
    assert len(list((tmp_path / "logs/vehicle0/episode00000/frames").glob("*.png"))) >= 5
    assert sim.stats.fence_breaches == 0


def test_heading_and_targets_follow_body_frame(make_sim, tmp_path):
    sim = make_sim()
    env = _env(sim, tmp_path)
    try:
        env.reset()
        start = env.vehicles[0].goal_enu.copy()
        # 4 waypoints of (0, +1 left, 0, 0): left of the start heading
        a = np.zeros((1, 4, 4), np.float32)
        a[..., 1] = 1.0
        env.step(a)
        goal = env.vehicles[0].goal_enu
        left = np.array([-np.sin(start[3]), np.cos(start[3])])
        np.testing.assert_allclose(goal[:2] - start[:2], 2.0 * left, atol=1e-6)
    finally:
        env.close()


def test_reset_never_flies_without_go_ahead_or_arming_opt_in(make_sim, tmp_path):
    sim = make_sim()
    env = _env(sim, tmp_path, go_ahead=None)
    with pytest.raises(OperatorRequired, match="go_ahead"):
        env.reset()
    env.close()
    env = _env(sim, tmp_path, go_ahead=lambda i, m: False)
    with pytest.raises(VehicleParked, match="refused"):
        env.reset()
    env.close()
    env = _env(sim, tmp_path, safety=SafetyConfig())  # allow_arming defaults to False
    with pytest.raises(OperatorRequired, match="allow_arming"):
        env.reset()
    env.close()
    assert not sim.snapshot()["armed"] and sim.stats.setpoints == 0


def test_adversarial_actions_closed_loop(make_sim, tmp_path):
    sim = make_sim()
    fence = Geofence(radius_m=3.0, min_altitude_m=1.0, max_altitude_m=4.0, margin_m=0.5)
    env = _env(sim, tmp_path, max_segments=50, takeoff_altitude_m=2.0,
               safety=SafetyConfig(allow_arming=True, max_speed_m_s=4.0, max_accel_m_s2=6.0,
                                   max_yaw_rate_deg_s=180.0, geofence=fence))
    rng = np.random.default_rng(1)
    try:
        env.reset()
        with pytest.raises(ValueError, match="shape"):
            env.step(np.zeros((1, 3, 4), np.float32))
        for value in (np.nan, np.inf, -np.inf):
            with pytest.raises(ValueError, match="finite"):
                env.step(np.full((1, 4, 4), value, np.float32))
        bad = [np.full((1, 4, 4), 1e9, np.float32), np.full((1, 4, 4), -1e9, np.float32)]  # clipped to +-1
        for i in range(6):
            a = bad[i] if i < len(bad) else np.tile([1.0, rng.uniform(-1, 1), rng.choice([-1, 1]), 0.3],
                                                    (1, 4, 1)).astype(np.float32)
            _, _, dones, infos = env.step(a)
            assert "parked" not in infos[0]
    finally:
        env.close()
    st = sim.stats
    assert st.fence_breaches == 0
    assert st.max_horizontal_distance_m <= 3.0 and st.max_altitude_m <= 4.0


def test_packet_loss_20_percent_mission_completes(make_sim, tmp_path):
    sim = make_sim(packet_loss=0.2, seed=3)
    # The simulated vehicle shares this process: late in a full run a garbage-collection pause once
    # stalled its sender past the 0.3 s staleness limit and parked the vehicle (CI). This test is about
    # loss, not staleness (test_supervisor.py covers that), so monitoring gets 1 s here.
    env = _env(sim, tmp_path, safety=SafetyConfig(allow_arming=True, max_speed_m_s=3.0, max_accel_m_s2=6.0,
                                                  max_yaw_rate_deg_s=180.0, telemetry_timeout_s=1.0,
                                                  max_position_age_s=1.0))
    try:
        env.reset()
        start = env.vehicles[0].goal_enu.copy()
        _, _, dones, infos = env.step(_forward())
        _, _, dones, infos = env.step(np.zeros((1, 4, 4), np.float32))
        assert dones[0] and infos[0]["end_reason"] == "stop"
        end = infos[0]["trajectory"][-1]
        assert abs(np.linalg.norm(end[:2] - start[:2]) - 2.0) < 0.4
    finally:
        env.close()


def test_pilot_takeover_ends_episode_and_parks(make_sim, tmp_path):
    sim = make_sim()
    env = _env(sim, tmp_path)
    try:
        env.reset()
        sim.pilot_set_mode("POSCTL")
        time.sleep(0.3)
        _, _, dones, infos = env.step(_forward())
        assert dones[0] and infos[0]["end_reason"] == "mode_override" and "parked" in infos[0]
        n = sim.stats.setpoints
        with pytest.raises(VehicleParked, match="taken over"):
            env.step(_forward())
        time.sleep(0.2)
        assert sim.stats.setpoints == n and sim.snapshot()["mode"] == "POSCTL"
    finally:
        env.close()
    assert sim.snapshot()["mode"] == "POSCTL"  # close() did not touch a taken-over vehicle


@pytest.mark.slow  # numba compiles the ray caster for this size: ~20 s on 2 cores
def test_real_renderer_scene(make_sim, tmp_path):
    render = pytest.importorskip("sb3_worldvln.envs.render")
    procgen = pytest.importorskip("sb3_worldvln.envs.procgen")
    sim = make_sim()
    renderer = render.Renderer(height=32, width=32)
    scene = procgen.make_outdoor_scene(0)
    cam = SimulatedCamera(lambda: np.array([0.0, 0.0, 2.0, 0.0]), 32, 32, scene=scene, renderer=renderer)
    frame, _ = cam.read()
    assert frame.shape == (32, 32, 3) and frame.std() > 1.0
    env = _env(sim, tmp_path, renderer=renderer, scene=scene)
    try:
        obs = env.reset()
        assert obs["frames"].std() > 1.0
    finally:
        env.close()


def test_opencv_camera_file_and_errors(tmp_path):
    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 30, (80, 60))
    for _ in range(10):
        writer.write(np.full((60, 80, 3), (0, 0, 200), np.uint8))  # BGR: pure red
    writer.release()
    cam = OpenCVCamera(path, 32, 48, max_age_s=0.3).start()
    try:
        frame, stamp = cam.read()
        assert frame.shape == (32, 48, 3) and frame.dtype == np.uint8
        assert frame[..., 0].mean() > frame[..., 2].mean()  # RGB order
        time.sleep(0.8)  # the 10-frame file ends: frames go stale
        with pytest.raises(CameraError, match="old"):
            cam.read()
    finally:
        cam.close()
    t0 = time.monotonic()
    with pytest.raises(CameraError, match="cannot open"):
        OpenCVCamera(str(tmp_path / "missing.avi"), 32, 32).start()
    with pytest.raises(CameraError, match="cannot open"):
        OpenCVCamera(99, 32, 32).start()
    assert time.monotonic() - t0 < 5.0


def test_spaces_equal_the_simulators_so_sim_trained_policies_load(make_sim, tmp_path):
    from sb3_worldvln.envs.aerial_vln import AerialVLNEnv

    env = _env(make_sim(), tmp_path)
    try:
        sim_env = AerialVLNEnv(height=32, width=32, segment_len=4, context_frames=3)
        assert env.observation_space == sim_env.observation_space
        assert env.action_space == sim_env.action_space
    finally:
        env.close()


def test_interface_fields_are_the_simulators_defaults_and_checks():
    from dataclasses import fields

    from sb3_worldvln.envs.config import EnvConfig, InterfaceConfig

    names = [f.name for f in fields(InterfaceConfig)]
    sim, vehicle = EnvConfig(), MAVLinkEnvConfig()
    assert {n: getattr(vehicle, n) for n in names} == {n: getattr(sim, n) for n in names}
    assert vehicle.num_frames == sim.num_frames == 1 + sim.context_frames
    for bad, match in (({"height": 8}, "height=8 is out of range; valid: 16 to 512"),
                       ({"step_yaw_deg": 0.0}, "step_yaw_deg=0.0 must be > 0")):
        for config in (EnvConfig, MAVLinkEnvConfig):
            with pytest.raises(ValueError, match=match):
                config(**bad)
    with pytest.raises(ValueError, match="waypoint_timeout_s=0"):
        MAVLinkEnvConfig(waypoint_timeout_s=0)


def test_trained_policy_flies_a_closed_loop_episode(make_sim, tmp_path):
    """A (tiny) policy trained in the simulator -> MAVLinkVecEnv -> UDP -> simulated vehicle -> simulated
    camera (the real ray caster) -> the policy again, until the episode ends; nothing leaves the fence."""
    from stable_baselines3 import PPO

    from sb3_worldvln.checkpoints import load_model
    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.policy import WorldVLNPolicy

    sim_env = AerialVLNVecEnv(2, height=32, width=32, segment_len=4, context_frames=4, max_segments=3)
    PPO(WorldVLNPolicy, sim_env, n_steps=4, batch_size=8, n_epochs=1,
        policy_kwargs={"preset": "tiny"}).learn(8).save(tmp_path / "policy.zip")
    model = load_model(str(tmp_path / "policy.zip"))

    sim = make_sim()
    safety = SafetyConfig(allow_arming=True, max_speed_m_s=3.0, max_accel_m_s2=6.0, max_yaw_rate_deg_s=180.0)
    cfg = MAVLinkEnvConfig(connect=[f"udpout://127.0.0.1:{sim.port}"], height=32, width=32, segment_len=4,
                           context_frames=4, max_segments=3, log_dir=str(tmp_path / "logs"), safety=safety,
                           instruction="fly forward 2 meters")
    env = MAVLinkVecEnv(cfg, [lambda pose_fn: SimulatedCamera(pose_fn, 32, 32)], go_ahead=lambda i, m: True)
    try:
        assert env.observation_space == sim_env.observation_space
        obs = env.reset()
        for _ in range(3):
            actions, _ = model.predict(obs, deterministic=True)
            obs, _, dones, infos = env.step(actions)
            if dones[0]:
                break
        assert dones[0] and infos[0]["end_reason"] in ("stop", "max_segments")
        assert infos[0]["terminal_observation"]["frames"].std() > 5  # real rendered frames came back
        assert sim.stats.fence_breaches == 0
    finally:
        env.close()


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_first_reset_succeeds_first_try_after_the_takeoff_finished(make_sim, make_tap, tmp_path, flavour):
    """Against the documented-behaviour vehicle (OFFBOARD after > 1 s of stream, 1 Hz heartbeats, AMSL
    takeoff on PX4): a fresh env's first reset works, at the asked altitude, and the stream starts only
    once the takeoff has finished."""
    sim = make_sim(flavour=flavour)
    tap = make_tap(sim)
    env = _env(sim, tmp_path, port=tap.port, takeoff_altitude_m=4.0)
    try:
        env.reset()
        snap = sim.snapshot()
        assert snap["mode"] == "OFFBOARD" and snap["armed"]
        assert snap["position"][2] == pytest.approx(-4.0, abs=0.3)  # above PX4's MIS_TAKEOFF_ALT of 2.5 m
        takeoffs = [m for _, m in tap.sent("COMMAND_LONG") if m.command == mavlink.MAV_CMD_NAV_TAKEOFF]
        asked = 488.0 + 4.0 if flavour == "px4" else 4.0  # PX4: home AMSL + height; ArduPilot: relative
        assert len(takeoffs) == 1 and takeoffs[0].param7 == pytest.approx(asked)
        setpoints = tap.sent("SET_POSITION_TARGET_LOCAL_NED")
        assert setpoints[0][1].z < -3.7  # the first setpoint went out at the takeoff altitude, not mid-climb
        modes = [(t, m) for t, m in tap.sent("COMMAND_LONG") if m.command == mavlink.MAV_CMD_DO_SET_MODE]
        # one request per mode and no re-send: OFFBOARD accepted on the first try (ArduPilot: GUIDED
        # before the takeoff, then once more as the stream starts, already in GUIDED)
        assert [m.confirmation for _, m in modes] == [0] * (1 if flavour == "px4" else 2)
        assert "Switching to Offboard is currently not available" not in " ".join(
            text for _, _, text in env.vehicles[0].link.statustexts)
        if flavour == "px4":
            assert modes[0][0] - setpoints[0][0] > 1.0  # asked only after more than a second of stream
    finally:
        env.close()


def test_non_finite_actions_raise_and_put_nothing_new_on_the_wire(make_sim, make_tap, tmp_path):
    sim = make_sim()
    tap = make_tap(sim)
    env = _env(sim, tmp_path, port=tap.port)
    try:
        env.reset()
        env.step(_forward())
        hold = env.vehicles[0].link.goal

        def settled(_):
            sps = tap.sent("SET_POSITION_TARGET_LOCAL_NED")
            return bool(sps) and np.allclose([sps[-1][1].x, sps[-1][1].y, sps[-1][1].z], hold[:3], atol=1e-4)
        env.vehicles[0].link.wait_for(settled, 3.0, "the stream to reach the goal")
        t0 = time.monotonic()
        bad = _forward()
        bad[0, 2, 1] = np.inf
        with pytest.raises(ValueError, match=r"actions\[0, 2, 1\] = inf.*finite"):
            env.step(bad)
        bad = _forward()
        bad[0, 0, 3] = np.nan
        with pytest.raises(ValueError, match=r"actions\[0, 0, 3\] = nan"):
            env.step(bad)
        with pytest.raises(ValueError, match=r"actions\[0, 0, 0\] = -inf"):
            env.step(np.full((1, 4, 4), -np.inf, np.float32))
        time.sleep(0.6)
        after = tap.sent("SET_POSITION_TARGET_LOCAL_NED", since=t0)
        assert len(after) >= 8  # the hold setpoint kept streaming (20 Hz)
        for _, m in after:
            np.testing.assert_allclose([m.x, m.y, m.z, m.yaw], hold, atol=1e-4)
        assert tap.sent("COMMAND_LONG", since=t0) == []
        _, _, dones, _ = env.step(_forward())  # the env still flies
        assert not dones[0]
    finally:
        env.close()


def test_finite_values_outside_the_box_are_clipped_not_refused():
    from sb3_worldvln.envs.mavlink.vec_env import check_finite, plan_segment

    config = MAVLinkEnvConfig(segment_len=4, log_dir=None)
    big = np.tile([1e9, -1e9, 3.0, -2.0], (4, 1))
    check_finite(big[None])  # finite: no error
    np.testing.assert_array_equal(plan_segment(big, config)[0],
                                  plan_segment(np.tile([1.0, -1.0, 1.0, -1.0], (4, 1)), config)[0])


def test_waypoint_timeout_and_reached_against_hand_computed_cases():
    from sb3_worldvln.envs.mavlink.vec_env import waypoint_reached, waypoint_timeout

    config = MAVLinkEnvConfig(log_dir=None, waypoint_timeout_s=3.0, waypoint_tolerance_m=0.3,
                              waypoint_tolerance_deg=10.0,
                              safety=SafetyConfig(max_speed_m_s=2.0, max_yaw_rate_deg_s=45.0))
    start = np.array([0.0, 0.0, 0.0, 0.0])
    # 3-4-0 m at 2 m/s = 2.5 s, 90 degrees at 45 deg/s = 2 s, plus the 3 s margin.
    assert waypoint_timeout(start, np.array([3.0, 4.0, 0.0, np.pi / 2]), config) == pytest.approx(7.5)
    # Yaw takes the short way round: 350 degrees is 10 degrees the other way.
    assert waypoint_timeout(start, np.array([0.0, 0.0, 0.0, np.radians(350)]), config) == pytest.approx(3 + 10 / 45)
    goal = np.array([1.0, 1.0, 1.0, np.radians(5)])
    assert waypoint_reached([1.2, 1.0, 1.1], np.radians(-4), goal, config)  # 0.22 m, 9 degrees
    assert not waypoint_reached([1.3, 1.0, 1.1], 0.0, goal, config)  # 0.32 m off
    assert not waypoint_reached([1.0, 1.0, 1.0], np.radians(-6), goal, config)  # 11 degrees off
    assert waypoint_reached([1.0, 1.0, 1.0], np.radians(5) + 2 * np.pi, goal, config)  # a full turn


def test_one_sided_signing_error_names_signing(make_sim, tmp_path):
    sim = make_sim(signing_key="correct horse battery staple", require_signing=True)
    env = _env(sim, tmp_path)  # no key here
    try:
        with pytest.raises(CommandError, match="signs its packets.*no signing key"):
            env.reset()
        assert not sim.snapshot()["armed"]
    finally:
        env.close()


def test_keyed_env_to_an_unsigned_vehicle_names_signing(make_sim, tmp_path):
    sim = make_sim()  # signs nothing
    with pytest.raises(TimeoutError, match="failed this link's MAVLink 2 signing check.*give the vehicle this "
                                           "signing key"):
        _env(sim, tmp_path, signing_key="correct horse battery staple", connect_timeout_s=1.5)
    assert not sim.snapshot()["armed"]


def test_offboard_refusal_quotes_the_vehicle_and_the_bounded_retry_recovers(make_sim, tmp_path):
    sim = make_sim()
    env = _env(sim, tmp_path, offboard_prestream_s=0.0, offboard_retries=0)  # asks at once, once
    try:
        with pytest.raises(CommandError, match="TEMPORARILY_REJECTED.*Switching to Offboard is currently not"):
            env.reset()
    finally:
        env.close()
    env = _env(sim, tmp_path, offboard_prestream_s=0.0, offboard_retries=4)  # 0.5 s apart: > 1 s of stream
    try:
        env.reset()
        assert sim.snapshot()["mode"] == "OFFBOARD"
    finally:
        env.close()
