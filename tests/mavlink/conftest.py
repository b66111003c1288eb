"""Fixtures: simulated vehicles on free loopback ports and links to them, always torn down."""

from __future__ import annotations

import select
import socket
import threading
import time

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


class PacketTap:
    """A loopback UDP relay between a companion (which sends to ``port``) and a vehicle listening on
    ``vehicle_port``; it records every companion -> vehicle MAVLink message as ``(monotonic time, msg)``,
    so tests can assert on what went on the wire rather than on what the sender says it sent."""

    def __init__(self, vehicle_port: int) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        self.down = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.down.bind(("127.0.0.1", 0))
        self.port = self.down.getsockname()[1]
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.up.connect(("127.0.0.1", vehicle_port))
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.messages: list = []
        self._lock = threading.Lock()
        self._companion = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.down, self.up], [], [], 0.05)
            for sock in ready:
                data, addr = sock.recvfrom(65535)
                if sock is self.down:
                    self._companion = addr
                    self.up.send(data)
                    msgs = self.parser.parse_buffer(bytearray(data)) or []
                    with self._lock:
                        self.messages.extend((time.monotonic(), m) for m in msgs)
                elif self._companion is not None:
                    self.down.sendto(data, self._companion)

    def sent(self, kind: str, since: float = -1.0) -> list:
        """``(t, msg)`` of every recorded message of type ``kind`` received at or after ``since``."""
        with self._lock:
            return [(t, m) for t, m in self.messages if t >= since and m.get_type() == kind]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.down.close()
        self.up.close()


@pytest.fixture
def make_tap():
    made: list[PacketTap] = []

    def factory(sim: SimVehicle) -> PacketTap:
        tap = PacketTap(sim.port)
        made.append(tap)
        return tap

    yield factory
    for tap in made:
        tap.close()
