"""Opening MAVLink 2 connections from URIs, reading whole packets, and signing keys.

URIs (MAVSDK's ``scheme://`` spelling and pymavlink's ``scheme:`` spelling are both accepted):

=====================================  ===========================================================
``udpin://HOST:PORT``                  listen (PX4 SITL's companion port 14540 sends here)
``udpout://HOST:PORT``                 send to a listening vehicle (it learns our address)
``tcp://HOST:PORT``                    connect to a TCP server (ArduPilot SITL: 5760)
``serial:///dev/ttyUSB0:57600``        a telemetry radio or the flight controller's USB/UART
=====================================  ===========================================================

Every connection speaks MAVLink 2 (signing needs it) whatever ``MAVLINK20`` says: pymavlink picks the
wire version from that environment variable at import time, so the parser object is replaced here.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

SCHEMES = ("udpin", "udpout", "tcp", "serial")
_URI = re.compile(r"^(?P<scheme>[a-z]+):(//)?(?P<rest>.+)$")


class MAVLinkURIError(ValueError):
    """A connection URI that cannot be opened as written."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed URI: ``scheme`` in :data:`SCHEMES`, ``host`` (or serial device path), ``port``
    (or baud rate)."""

    scheme: str
    host: str
    port: int

    @property
    def pymavlink_device(self) -> str:
        if self.scheme == "serial":
            return self.host
        return f"{self.scheme}:{self.host}:{self.port}"


def parse_uri(uri: str) -> Endpoint:
    """Parse and validate a connection URI (see the module docstring); raises :class:`MAVLinkURIError`."""
    if not isinstance(uri, str):
        raise MAVLinkURIError(f"connection URI must be a string, got {type(uri).__name__}")
    m = _URI.match(uri.strip())
    if m is None or m["scheme"] not in SCHEMES:
        raise MAVLinkURIError(
            f"cannot parse MAVLink URI {uri!r}; expected one of udpin://HOST:PORT, udpout://HOST:PORT, "
            "tcp://HOST:PORT, serial:///dev/ttyUSB0:BAUD"
        )
    host, sep, port_text = m["rest"].rpartition(":")
    if not sep or not host or not port_text.isdigit():
        raise MAVLinkURIError(f"{uri!r}: missing HOST:PORT (or DEVICE:BAUD for serial)")
    port = int(port_text)
    if m["scheme"] == "serial":
        if port <= 0:
            raise MAVLinkURIError(f"{uri!r}: baud rate {port} must be > 0")
    elif not 0 <= port <= 65535:
        raise MAVLinkURIError(f"{uri!r}: port {port} is out of range; valid: 0 to 65535")
    return Endpoint(m["scheme"], host, port)


def open_connection(uri: str, source_system: int, source_component: int) -> mavutil.mavfile:
    """Open ``uri`` as a non-blocking pymavlink connection speaking MAVLink 2.

    :raises MAVLinkURIError: unparsable URI.
    :raises ConnectionError: the socket or serial port could not be opened (in bounded time).
    :raises ImportError: a serial URI without pyserial (the ``serial`` extra).
    """
    ep = parse_uri(uri)
    try:
        if ep.scheme == "serial":
            try:
                import serial  # noqa: F401
            except ImportError as e:
                raise ImportError(
                    "serial MAVLink links need pyserial: pip install 'sb3-worldvln[serial]'"
                ) from e
            conn = mavutil.mavlink_connection(ep.host, baud=ep.port, source_system=source_system,
                                              source_component=source_component)
        elif ep.scheme == "tcp":
            conn = mavutil.mavlink_connection(ep.pymavlink_device, source_system=source_system,
                                              source_component=source_component, retries=1,
                                              reconnect_delay=0.1)
        else:
            conn = mavutil.mavlink_connection(ep.pymavlink_device, source_system=source_system,
                                              source_component=source_component)
    except ImportError:
        raise
    except Exception as e:  # socket.gaierror, OSError, serial.SerialException all land here
        raise ConnectionError(f"cannot open MAVLink link {uri!r}: {e}") from e
    conn.mav = mavlink.MAVLink(conn, srcSystem=source_system, srcComponent=source_component)
    conn.mav.robust_parsing = True
    return conn


def bound_port(conn: mavutil.mavfile) -> int:
    """The local port a UDP connection is bound to (useful after binding port 0)."""
    return int(conn.port.getsockname()[1])


def read_messages(conn: mavutil.mavfile) -> list:
    """Every message in the bytes waiting on ``conn`` now (non-blocking; [] when none).

    Packets failing CRC or signature checks come back as ``BAD_DATA`` messages so callers can count
    and report them.
    """
    out: list = []
    for _ in range(64):  # bounded: at most 64 reads per call
        try:
            data = conn.recv(4096) if conn.__class__.__name__ != "mavudp" else conn.recv()
        except (OSError, ConnectionError):
            return out
        if not data:
            return out
        msgs = conn.mav.parse_buffer(bytearray(data) if isinstance(data, (bytes, bytearray)) else data)
        if msgs:
            out.extend(msgs)
    return out


def signing_key(secret: str | bytes) -> bytes:
    """The 32-byte MAVLink 2 signing key of ``secret``.

    A 64-character hex string is the key itself (the form PX4 and ArduPilot store); any other string
    is a passphrase hashed with SHA-256, as MAVProxy's ``signing setup PASSPHRASE`` does; 32 raw bytes
    are used as they are.
    """
    if isinstance(secret, (bytes, bytearray)):
        if len(secret) != 32:
            raise ValueError(f"a raw signing key must be 32 bytes, got {len(secret)}")
        return bytes(secret)
    if not isinstance(secret, str) or not secret:
        raise ValueError("signing secret must be a non-empty string or 32 bytes")
    if re.fullmatch(r"[0-9a-fA-F]{64}", secret):
        return bytes.fromhex(secret)
    return hashlib.sha256(secret.encode()).digest()


def setup_signing(conn: mavutil.mavfile, key: bytes, accept_unsigned: bool) -> None:
    """Sign everything ``conn`` sends with ``key``; check every signed packet it receives.

    :param accept_unsigned: accept unsigned packets too (a vehicle not yet requiring signing). When
        False, unsigned and wrongly signed packets are rejected (they arrive as ``BAD_DATA``).
    """
    conn.setup_signing(key, sign_outgoing=True,
                       allow_unsigned_callback=(lambda mav, msg_id: True) if accept_unsigned else None)

