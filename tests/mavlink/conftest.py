"""Fixtures: simulated vehicles on free loopback ports and links to them, always torn down."""

from __future__ import annotations

import socket

import pytest

from sb3_worldvln.envs.mavlink.link import LinkConfig, MAVLinkLink
from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig


def free_udp_port() -> int:
    """A UDP port nobody listens on (bound to 0, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def make_sim():
    made: list[SimVehicle] = []

    def factory(**kwargs) -> SimVehicle:
        kwargs.setdefault("max_speed_m_s", 6.0)
        kwargs.setdefault("max_accel_m_s2", 6.0)
        v = SimVehicle(SimVehicleConfig(**kwargs)).start()
        made.append(v)
        return v

    yield factory
    for v in made:
        v.stop()


@pytest.fixture
def make_link():
    made: list[MAVLinkLink] = []

    def factory(sim: SimVehicle, connect: bool = True, **kwargs) -> MAVLinkLink:
        kwargs.setdefault("max_speed_m_s", 4.0)
        kwargs.setdefault("accel_m_s2", 4.0)
        kwargs.setdefault("connect_timeout_s", 3.0)
        link = MAVLinkLink(LinkConfig(uri=f"udpout://127.0.0.1:{sim.port}", **kwargs))
        made.append(link)
        return link.connect() if connect else link

    yield factory
    for link in made:
        link.close()


@pytest.fixture
def free_port() -> int:
    return free_udp_port()
