"""The simulated vehicle's PX4 behaviour, driven through a raw pymavlink connection or a link."""

import time
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sb3_worldvln.envs.mavlink import modes
from sb3_worldvln.envs.mavlink.link import CommandError
from sb3_worldvln.envs.mavlink.transport import open_connection, read_messages
from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig


def _arm_offboard(link, sim):
    link.enter_offboard(1.2)
    link.arm()


def test_config_validation():
    with pytest.raises(ValueError, match="127.0.0.1"):
        SimVehicleConfig(uri="udpin://0.0.0.0:14540")
    with pytest.raises(ValueError, match="packet_loss"):
        SimVehicleConfig(packet_loss=1.5)
    with pytest.raises(ValueError, match="signing_key"):
        SimVehicleConfig(require_signing=True)


def test_telemetry_messages(make_sim):
    sim = make_sim()
    conn = open_connection(f"udpout://127.0.0.1:{sim.port}", 255, 190)
    try:
        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        seen: dict = {}
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            for m in read_messages(conn):
                seen.setdefault(m.get_type(), m)
            time.sleep(0.01)
    finally:
        conn.close()
    for kind in ("HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE", "SYS_STATUS",
                 "GLOBAL_POSITION_INT"):
        assert kind in seen, kind
    hb = seen["HEARTBEAT"]
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert modes.decode_mode("px4", hb.custom_mode) == "HOLD"
    assert seen["EXTENDED_SYS_STATE"].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_offboard_rejected_until_the_stream_ran_over_a_second(make_sim, make_link):
    sim = make_sim()
    link = make_link(sim)
    with pytest.raises(CommandError, match="TEMPORARILY_REJECTED.*Switching to Offboard is currently not available"):
        link.set_mode("OFFBOARD")
    link.start_streaming()
    link.wait_for(lambda s: sim.stats.setpoints >= 10, 2.0, "a streamed half second")
    result = link.command(mavlink.MAV_CMD_DO_SET_MODE, modes.set_mode_params("px4", "OFFBOARD"))
    assert result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # 20 Hz for ~0.5 s: not yet
    assert sim.snapshot()["mode"] == "HOLD"
    link.enter_offboard(1.2)
    assert sim.snapshot()["mode"] == "OFFBOARD"


def test_lenient_vehicle_accepts_a_short_stream(make_sim, make_link):
    sim = make_sim(lenient=True)
    link = make_link(sim)
    link.start_streaming()
    link.wait_for(lambda s: sim.stats.setpoints >= 10, 2.0, "a streamed half second")
    link.set_mode("OFFBOARD")
    assert sim.snapshot()["mode"] == "OFFBOARD"


def _heartbeat_gaps(sim, seconds: float, action) -> list[float]:
    """Times between HEARTBEATs seen on a raw connection while ``action(conn)`` changes the mode."""
    conn = open_connection(f"udpout://127.0.0.1:{sim.port}", 255, 190)
    stamps: list[float] = []
    try:
        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        deadline, acted = time.monotonic() + seconds, False
        while time.monotonic() < deadline:
            for m in read_messages(conn):
                if m.get_type() == "HEARTBEAT":
                    stamps.append(time.monotonic())
            if len(stamps) >= 2 and not acted:
                action(conn)
                acted = True
            time.sleep(0.005)
    finally:
        conn.close()
    return list(np.diff(stamps))


@pytest.mark.parametrize("lenient", [False, True])
def test_heartbeats_1hz_with_no_extra_ones_on_a_change(make_sim, lenient):
    sim = make_sim(lenient=lenient)
    gaps = _heartbeat_gaps(sim, 3.5, lambda conn: conn.mav.command_long_send(
        1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    assert sim.snapshot()["armed"]
    if lenient:
        assert min(gaps) < 0.5  # the extra HEARTBEAT right after arming
    else:
        assert len(gaps) >= 2 and min(gaps) > 0.8 and max(gaps) < 1.3, gaps


def test_offboard_flight_and_loss_failsafe(make_sim, make_link):
    sim = make_sim()
    link = make_link(sim)
    _arm_offboard(link, sim)
    link.set_goal(np.array([2.0, -1.0, -3.0, 0.5]))
    link.wait_for(lambda s: np.linalg.norm(s.position - [2, -1, -3]) < 0.1, 6.0, "goal")
    assert abs(link.state.yaw - 0.5) < 0.05
    link.stop_streaming()
    t0 = time.monotonic()
    link.wait_for(lambda s: sim.snapshot()["mode"] == "HOLD", 3.0, "offboard-loss failsafe")
    assert 0.8 <= time.monotonic() - t0 < 1.3  # COM_OF_LOSS_T = 1 s after the last setpoint, not later
    assert ("HOLD", "offboard_loss") in sim.stats.mode_history
    link.wait_for(lambda s: s.mode == "HOLD", 1.5, "the next 1 Hz HEARTBEAT showing Hold")
    assert any("offboard lost" in t for _, _, t in link.statustexts)


def test_body_offset_frame_rejected(make_sim, make_link):
    sim = make_sim()
    link = make_link(sim)
    _arm_offboard(link, sim)
    link.stop_streaming()
    before = sim.stats.rejected_setpoints
    for _ in range(10):
        link._outbox.append(lambda mav: mav.set_position_target_local_ned_send(
            0, 1, 1, mavlink.MAV_FRAME_BODY_OFFSET_NED, 0b110111111000, 5.0, 0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0))
        time.sleep(0.02)
    time.sleep(0.2)
    assert sim.stats.rejected_setpoints >= before + 8
    assert sim.snapshot()["position"][0] < 0.1


def test_takeoff_land_and_disarm(make_sim, make_link):
    sim = make_sim()
    link = make_link(sim)
    with pytest.raises(CommandError, match="DENIED.*Takeoff denied: disarmed"):
        link.command_ok(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 2.0), what="takeoff")
    link.arm()
    home = link.wait_for(lambda s: np.isfinite(s.home_altitude_amsl), 2.0, "home").home_altitude_amsl
    assert home == pytest.approx(488.0)  # GLOBAL_POSITION_INT: AMSL and relative altitude
    nan = float("nan")
    link.command_ok(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, nan, nan, nan, home + 4.0))  # PX4: AMSL
    link.wait_for(lambda s: s.mode == "HOLD" and s.position[2] < -3.8, 8.0, "takeoff done")
    assert link.state.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    link.command_ok(mavlink.MAV_CMD_NAV_LAND)
    link.wait_for(lambda s: not s.armed, 8.0, "landed and disarmed")
    assert sim.snapshot()["position"][2] == pytest.approx(0.0, abs=0.05)


def test_own_geofence_holds_and_counts(make_sim, make_link):
    sim = make_sim(fence_radius_m=2.0)
    link = make_link(sim)
    _arm_offboard(link, sim)
    link.set_goal(np.array([0.0, 0.0, -1.0, 0.0]))
    time.sleep(1.0)
    link.set_goal(np.array([10.0, 0.0, -1.0, 0.0]))
    link.wait_for(lambda s: s.mode == "HOLD", 6.0, "geofence hold")
    assert sim.stats.fence_breaches == 1
    assert sim.stats.max_horizontal_distance_m < 4.0


def test_faults_battery_pilot_link(make_sim, make_link):
    sim = make_sim()
    link = make_link(sim)
    _arm_offboard(link, sim)
    link.set_goal(np.array([0.0, 0.0, -2.0, 0.0]))
    link.wait_for(lambda s: s.position[2] < -1.5, 4.0, "climb")
    sim.pilot_set_mode("POSCTL")
    link.wait_for(lambda s: s.mode == "POSCTL", 2.0, "pilot mode in heartbeat")
    sim.set_battery(3.0)
    link.wait_for(lambda s: s.mode == "LAND" and s.battery_pct <= 3, 2.0, "battery critical landing")
    t_before = link.state.t_position
    sim.drop_link(0.5)
    time.sleep(0.3)
    assert link.state.t_position - t_before < 0.2  # telemetry stopped
    link.wait_for(lambda s: s.t_position > time.monotonic() - 0.1, 2.0, "telemetry back")


def test_ardupilot_flavour_guided(make_sim, make_link):
    sim = make_sim(flavour="ardupilot")
    link = make_link(sim)
    assert link.state.flavour == "ardupilot"
    link.set_mode("OFFBOARD")  # GUIDED needs no stream on ArduPilot
    assert modes.encode_mode("ardupilot", sim.snapshot()["mode"]) == 4
    link.arm()
    link.command_ok(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 2.0))
    link.wait_for(lambda s: s.position[2] < -1.8, 5.0, "guided takeoff")
    assert link.state.mode == "OFFBOARD"


def test_run_in_foreground_is_bounded():
    sim = SimVehicle(SimVehicleConfig())
    t0 = time.monotonic()
    sim.run(duration_s=0.2)
    sim.stop()
    assert time.monotonic() - t0 < 1.0


def test_px4_takeoff_below_mis_takeoff_alt_climbs_to_it(make_sim, make_link):
    sim = make_sim(mis_takeoff_alt_m=3.0)
    link = make_link(sim)
    link.arm()
    # a relative 1.5 m sent as param7 (the old bug) reads as far below home AMSL: raised to MIS_TAKEOFF_ALT
    link.command_ok(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, float("nan"), 0, 0, 1.5))
    link.wait_for(lambda s: s.mode == "HOLD" and s.position[2] < -2.8, 8.0, "takeoff done")
    assert any("minimum takeoff altitude" in t for _, _, t in link.statustexts)


def test_ardupilot_takeoff_altitude_is_relative(make_sim, make_link):
    sim = make_sim(flavour="ardupilot")
    link = make_link(sim)
    link.set_mode("OFFBOARD")
    link.arm()
    link.command_ok(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 3.0))
    link.wait_for(lambda s: s.position[2] < -2.8, 8.0, "guided takeoff")
    time.sleep(0.5)
    assert sim.snapshot()["position"][2] == pytest.approx(-3.0, abs=0.2) and link.state.mode == "OFFBOARD"


def test_offline_steps_show_inertia_overshoot():
    sim = SimVehicle(SimVehicleConfig(max_speed_m_s=4.0, max_accel_m_s2=4.0))
    try:
        sim.armed, sim.mode, sim.position[:] = True, "OFFBOARD", (0.0, 0.0, -2.0)
        dt, peak = 0.02, 0.0
        for i in range(400):
            sim.step_offline(dt, i * dt, setpoint=np.array([3.0, 0.0, -2.0, 0.0]))
            peak = max(peak, sim.position[0])
        assert 3.0 < peak < 3.3 and abs(sim.position[0] - 3.0) < 0.02  # lags, overshoots a little, settles
        assert sim.mode == "OFFBOARD"
    finally:
        sim.stop()


@pytest.mark.parametrize("lenient", [False, True])
def test_sim_vehicle_cli_is_documented_by_default_and_lenient_on_request(free_port, make_link, lenient):
    """``sb3-worldvln sim-vehicle`` in the foreground: by default OFFBOARD after half a second of stream is
    refused as PX4 refuses it; ``--lenient`` accepts it (the older, forgiving vehicle)."""
    import threading

    from sb3_worldvln.cli import main

    args = ["sim-vehicle", "--connect", f"udpin://127.0.0.1:{free_port}", "--duration", "4"]
    runner = threading.Thread(target=main, args=(args + ["--lenient"] * lenient,), daemon=True)
    runner.start()
    try:
        link = make_link(SimpleNamespace(port=free_port))
        link.start_streaming()
        time.sleep(0.5)
        result = link.command(mavlink.MAV_CMD_DO_SET_MODE, modes.set_mode_params("px4", "OFFBOARD"))
        expected = mavlink.MAV_RESULT_ACCEPTED if lenient else mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        assert result == expected
    finally:
        runner.join(timeout=6.0)
    assert not runner.is_alive()
