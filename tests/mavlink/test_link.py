"""Link: URIs, bounded failures, commands, the setpoint ramp, and MAVLink 2 signing."""

import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sb3_worldvln.envs.mavlink.link import CommandError, LinkConfig, MAVLinkLink
from sb3_worldvln.envs.mavlink.transport import (
    MAVLinkURIError,
    open_connection,
    parse_uri,
    setup_signing,
    signing_key,
)

KEY_A = "correct horse battery staple"
KEY_B = "another key entirely"


@pytest.mark.parametrize("uri", ["udpin://127.0.0.1:14540", "udpin:127.0.0.1:14540", "udpout://localhost:1",
                                 "tcp://127.0.0.1:5760", "serial:///dev/ttyUSB0:57600"])
def test_parse_good_uris(uri):
    ep = parse_uri(uri)
    assert ep.scheme in uri and ep.port > 0


@pytest.mark.parametrize("uri", ["", "udp://", "bogus://1.2.3.4:5", "udpin://127.0.0.1", "udpin://:14540",
                                 "udpin://127.0.0.1:99999", "serial:///dev/ttyUSB0"])
def test_bad_uris_fail_fast_with_a_clear_message(uri):
    t0 = time.monotonic()
    with pytest.raises(MAVLinkURIError, match="URI|PORT|port|BAUD"):
        MAVLinkLink(LinkConfig(uri=uri))
    assert time.monotonic() - t0 < 0.1


def test_unreachable_vehicle_times_out_in_bounded_time(free_port):
    link = MAVLinkLink(LinkConfig(uri=f"udpout://127.0.0.1:{free_port}", connect_timeout_s=0.5))
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match="no autopilot HEARTBEAT"):
        link.connect()
    assert time.monotonic() - t0 < 1.5
    assert not link.alive


def test_streaming_waits_for_position_then_fails_in_bounded_time(free_port):
    # connect() returns on the first HEARTBEAT; the first position can come later (a CI failure
    # showed it), so start_streaming waits for it instead of failing at once.
    link = MAVLinkLink(LinkConfig(uri=f"udpout://127.0.0.1:{free_port}", connect_timeout_s=0.3))
    t0 = time.monotonic()
    with pytest.raises(CommandError, match="position telemetry"):
        link.start_streaming()
    assert 0.3 <= time.monotonic() - t0 < 1.0
    assert not link.streaming
    link.close()


def test_unreachable_tcp_and_missing_serial(free_port):
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match="cannot open"):
        MAVLinkLink(LinkConfig(uri=f"tcp://127.0.0.1:{free_port}"))
    with pytest.raises(ConnectionError, match="cannot open"):
        MAVLinkLink(LinkConfig(uri="serial:///dev/does-not-exist:57600"))
    assert time.monotonic() - t0 < 5.0


def test_signing_key_forms():
    hexkey = "ab" * 32
    assert signing_key(hexkey) == bytes.fromhex(hexkey)
    assert len(signing_key("passphrase")) == 32
    with pytest.raises(ValueError, match="32 bytes"):
        signing_key(b"short")


def test_setpoint_ramp_respects_speed_limit(make_sim, make_link):
    sim = make_sim()
    link = make_link(sim, max_speed_m_s=2.0, accel_m_s2=4.0)
    link.enter_offboard(1.2)
    link.arm()
    link.set_goal(np.array([0.0, 0.0, -1.0, 0.0]))
    link.wait_for(lambda s: s.position[2] < -0.95, 4.0, "climb")
    time.sleep(0.3)
    link.set_goal(np.array([4.0, 0.0, -1.0, 0.0]))
    speeds = []
    deadline = time.monotonic() + 4.0
    while time.monotonic() < deadline and link.state.position[0] < 3.5:
        speeds.append(np.linalg.norm(link.state.velocity))
        time.sleep(0.02)
    assert link.state.position[0] >= 3.5
    assert max(speeds) < 2.0 * 1.15  # the setpoint moves at <= 2 m/s; tracking adds a little


def test_command_without_ack_raises_after_retries(make_sim, make_link):
    sim = make_sim()
    link = make_link(sim, command_timeout_s=0.1, command_retries=2)
    sim.drop_link(5.0)
    t0 = time.monotonic()
    with pytest.raises(CommandError, match="3 attempts") as err:
        link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
    assert time.monotonic() - t0 < 0.6
    assert "signing" not in str(err.value)  # nothing here suggests a signing mismatch


def test_signed_link_flies(make_sim, make_link):
    sim = make_sim(signing_key=KEY_A, require_signing=True)
    link = make_link(sim, signing_key=KEY_A)
    link.arm()
    assert sim.snapshot()["armed"]
    assert sim.stats.rejected_packets == 0


def test_unsigned_client_changes_nothing(make_sim, make_link):
    sim = make_sim(signing_key=KEY_A, require_signing=True)
    link = make_link(sim)  # no key: it can read the signed telemetry but its packets are dropped
    with pytest.raises(CommandError, match="no COMMAND_ACK.*signs its packets.*no signing key"):
        link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s=0.2, retries=2)
    link.start_streaming()
    time.sleep(0.5)
    with pytest.raises(CommandError):
        link.command(mavlink.MAV_CMD_DO_SET_MODE, (1, 6, 0), timeout_s=0.2, retries=0)
    snap = sim.snapshot()
    assert not snap["armed"] and snap["mode"] == "HOLD"
    assert sim.stats.setpoints == 0 and sim.stats.rejected_packets > 10
    assert sim.stats.commands.total() == 0
    time.sleep(1.1)
    assert any("Rejected unsigned" in t for _, _, t in link.statustexts)  # reported to the sender


def test_wrong_key_client_changes_nothing(make_sim):
    sim = make_sim(signing_key=KEY_A, require_signing=True)
    conn = open_connection(f"udpout://127.0.0.1:{sim.port}", 245, 191)
    try:
        setup_signing(conn, signing_key(KEY_B), accept_unsigned=False)
        for _ in range(10):
            conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 6, 0, 0, 0, 0)
            time.sleep(0.02)
        time.sleep(0.2)
    finally:
        conn.close()
    snap = sim.snapshot()
    assert not snap["armed"] and snap["mode"] == "HOLD"
    assert sim.stats.commands.total() == 0 and sim.stats.rejected_packets >= 20


@pytest.mark.parametrize("vehicle_key", [KEY_A, None], ids=["other_key", "vehicle_unsigned"])
def test_keyed_link_to_a_vehicle_without_its_key_names_signing(make_sim, vehicle_key):
    """The other one-sided case: this link signs and checks, the vehicle signs with another key or not at
    all, so every HEARTBEAT fails our check and connect() says why instead of blaming the URI."""
    sim = make_sim(signing_key=vehicle_key, require_signing=vehicle_key is not None)
    link = MAVLinkLink(LinkConfig(uri=f"udpout://127.0.0.1:{sim.port}", signing_key=KEY_B,
                                  connect_timeout_s=1.5))
    with pytest.raises(TimeoutError, match=r"no autopilot HEARTBEAT.*\d+ packets from the vehicle failed this "
                                           r"link's MAVLink 2 signing check \(unsigned, or signed with another key"):
        link.connect()


def test_unreachable_vehicle_timeout_does_not_blame_signing(free_port):
    link = MAVLinkLink(LinkConfig(uri=f"udpout://127.0.0.1:{free_port}", signing_key=KEY_A, connect_timeout_s=0.3))
    with pytest.raises(TimeoutError, match="URI direction") as err:
        link.connect()
    assert "failed this link's" not in str(err.value)


@pytest.mark.parametrize("what", ["mode", "arming"])
def test_confirmations_wait_for_the_1hz_heartbeat_without_resending(make_sim, make_link, what):
    """Against a vehicle that sends HEARTBEAT at 1 Hz and nothing extra (plus 0.1 s latency each way),
    a change commanded just after a HEARTBEAT shows about a second later: the confirmation budget
    waits for it, so the command goes out once and is not re-sent as if it had been lost."""
    sim = make_sim(latency_s=0.1)
    link = make_link(sim)
    seen = link.state.t_heartbeat
    link.wait_for(lambda s: s.t_heartbeat > seen, 2.0, "a fresh HEARTBEAT")
    t0 = time.monotonic()
    if what == "mode":
        link.set_mode("POSCTL")
        command = mavlink.MAV_CMD_DO_SET_MODE
    else:
        link.arm()
        command = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    elapsed = time.monotonic() - t0
    assert 0.7 < elapsed < 1.6, elapsed  # the next 1 Hz HEARTBEAT confirmed it, not an extra one
    assert sim.stats.commands[command] == 1
