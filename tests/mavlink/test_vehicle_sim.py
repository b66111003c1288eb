"""The simulated vehicle's PX4 behaviour, driven through a raw pymavlink connection or a link."""

import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sb3_worldvln.envs.mavlink import modes
from sb3_worldvln.envs.mavlink.transport import open_connection, read_messages
from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig


def _arm_offboard(link, sim):
    link.start_streaming()
    time.sleep(0.6)
    link.set_mode("OFFBOARD")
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


def test_offboard_rejected_without_setpoint_stream(make_sim, make_link):
    sim = make_sim()
    link = make_link(sim)
    result = link.command(mavlink.MAV_CMD_DO_SET_MODE, modes.set_mode_params("px4", "OFFBOARD"))
    assert result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert sim.snapshot()["mode"] == "HOLD"
    link.start_streaming()
    time.sleep(0.6)
    link.set_mode("OFFBOARD")
    assert sim.snapshot()["mode"] == "OFFBOARD"


def test_offboard_flight_and_loss_failsafe(make_sim, make_link):
    sim = make_sim()
    link = make_link(sim)
    _arm_offboard(link, sim)
    link.set_goal(np.array([2.0, -1.0, -3.0, 0.5]))
    link.wait_for(lambda s: np.linalg.norm(s.position - [2, -1, -3]) < 0.1, 6.0, "goal")
    assert abs(link.state.yaw - 0.5) < 0.05
    link.stop_streaming()
    t0 = time.monotonic()
    link.wait_for(lambda s: s.mode == "HOLD", 3.0, "offboard-loss failsafe")
    assert time.monotonic() - t0 >= 0.3  # not before the 0.5 s loss timeout
    assert ("HOLD", "offboard_loss") in sim.stats.mode_history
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
    assert link.command(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 2.0)) == mavlink.MAV_RESULT_DENIED
    link.arm()
    link.command_ok(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, float("nan"), 0, 0, 2.0))
    link.wait_for(lambda s: s.mode == "HOLD" and s.position[2] < -1.8, 5.0, "takeoff done")
    link.command_ok(mavlink.MAV_CMD_NAV_LAND)
    link.wait_for(lambda s: not s.armed, 5.0, "landed and disarmed")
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
