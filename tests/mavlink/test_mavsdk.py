"""An independent client: MAVSDK (C++ library inside the ``mavsdk`` 4.x wheel) flies the simulated
vehicle in offboard mode, so the simulator is checked against code nobody here wrote."""

import socket
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")


def test_mavsdk_arms_offboards_and_moves(make_sim):
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, PositionNedYaw

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    drone.add_any_connection(f"udpin://127.0.0.1:{port}")
    sim = make_sim(uri=f"udpout://127.0.0.1:{port}")
    system = drone.first_autopilot(5.0)
    assert system is not None, "MAVSDK did not discover the simulated vehicle"
    offboard = Offboard(system)
    offboard.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
    time.sleep(1.2)  # MAVSDK streams the setpoint; PX4 wants it before OFFBOARD
    Action(system).arm()
    offboard.set_position_ned(PositionNedYaw(2.0, 1.0, -3.0, 30.0))
    offboard.start()
    deadline = time.monotonic() + 6.0
    while time.monotonic() < deadline:
        snap = sim.snapshot()
        if abs(snap["position"][0] - 2.0) < 0.2 and abs(snap["position"][2] + 3.0) < 0.2:
            break
        time.sleep(0.05)
    snap = sim.snapshot()
    assert snap["armed"] and snap["mode"] == "OFFBOARD"
    assert abs(snap["position"][0] - 2.0) < 0.2 and abs(snap["position"][1] - 1.0) < 0.2
    assert abs(snap["position"][2] + 3.0) < 0.2
