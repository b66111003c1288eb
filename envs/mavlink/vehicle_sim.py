"""A simulated multicopter that speaks PX4-flavoured (or ArduPilot-flavoured) MAVLink 2 over UDP.

It exists so that the whole companion stack (link, safety layer, :class:`MAVLinkVecEnv`, the ``fly``
CLI) runs closed-loop on one machine, and so that an independent client (MAVSDK) can be checked
against it. By default it follows the autopilots' documented behaviour (``lenient=False``); each rule
below names the page it follows:

* OFFBOARD entry (PX4): refused with ``MAV_RESULT_TEMPORARILY_REJECTED`` and the STATUSTEXT
  "Switching to Offboard is currently not available" until setpoints have streamed for more than
  ``offboard_min_stream_s`` (1 s) at more than ``offboard_min_rate_hz`` (2 Hz); arming in OFFBOARD
  needs the same. PX4 User Guide v1.16, *Offboard Mode* ("PX4 requires that the external controller
  provides a continuous 2Hz 'proof of life' signal ... PX4 enables offboard control only after
  receiving the signal for more than a second"), docs.px4.io/v1.16/en/flight_modes/offboard.html
  (the v1.18 page only says the stream "should be active before switching").
* Offboard loss (PX4): no setpoint for ``offboard_loss_timeout_s`` (``COM_OF_LOSS_T``, default 1.0 s
  in ``commander_params.c``) in OFFBOARD switches to ``offboard_loss_mode`` (Hold here;
  ``COM_OBL_RC_ACT`` picks it on a real vehicle). PX4 parameter reference, ``COM_OF_LOSS_T`` and
  ``COM_OBL_RC_ACT``, docs.px4.io/main/en/advanced_config/parameter_reference.html.
* Takeoff (PX4): ``MAV_CMD_NAV_TAKEOFF`` param7 is an altitude AMSL (PX4's navigator takes it so; the home
  is ``home_amsl_m`` above sea level); below home + ``MIS_TAKEOFF_ALT``
  (``mis_takeoff_alt_m``, default 2.5 m, "the minimum altitude the system will take off to") it is
  raised to that with the STATUSTEXT "Using minimum takeoff altitude", as older PX4 releases do
  (today's ``src/modules/navigator/takeoff.cpp`` flies a finite param7 as given and uses
  ``MIS_TAKEOFF_ALT`` only for a NaN one, never descending); NaN means home + ``MIS_TAKEOFF_ALT``;
  AUTO.TAKEOFF climbs, then the vehicle holds (AUTO.LOITER). MAVLink command reference,
  ``MAV_CMD_NAV_TAKEOFF``, mavlink.io/en/messages/common.html#MAV_CMD_NAV_TAKEOFF; PX4 parameter
  reference, ``MIS_TAKEOFF_ALT``; PX4 *Takeoff Mode* (docs.px4.io/v1.16/en/flight_modes_mc/takeoff.html).
* ArduPilot (ArduCopter): GUIDED needs no setpoint stream and holds the last target when the stream
  stops; takeoff only from GUIDED, armed, with param7 relative to home; it stays in GUIDED. ArduPilot
  Copter docs, *Guided Mode* (ardupilot.org/copter/docs/ac2_guidedmode.html) and *Copter Commands in
  Guided Mode* (ardupilot.org/dev/docs/copter-commands-in-guided-mode.html).
* HEARTBEAT at 1 Hz only, none extra on a mode or arming change, so a companion sees a change up to a
  second late. MAVLink *HEARTBEAT* (mavlink.io/en/messages/common.html#HEARTBEAT) and the heartbeat
  microservice (mavlink.io/en/services/heartbeat.html). COMMAND_ACK for every COMMAND_LONG
  (mavlink.io/en/services/command.html).
* Inertia: a position loop (gain ``position_gain``) feeding a velocity loop with time constant
  ``velocity_time_constant_s``, with speed, vertical-speed, acceleration and yaw-rate limits, so the
  vehicle lags its setpoint and overshoots a little when it stops (a geofence margin is measurable).

``lenient=True`` keeps the older, forgiving behaviour for quick experiments: OFFBOARD once the stream
runs at more than 2 Hz, an extra HEARTBEAT on every change, param7 read as relative altitude, a 0.5 s
offboard-loss timeout and a point mass that brakes exactly on its target.

Also modelled: LOCAL_POSITION_NED and ATTITUDE (30 Hz), GLOBAL_POSITION_INT (5 Hz, AMSL and relative
altitude), EXTENDED_SYS_STATE (landed state) and SYS_STATUS (2 Hz), HOME_POSITION and
AUTOPILOT_VERSION on request; arming only on the ground with battery; LAND descends and disarms on
touchdown; RTL climbs, returns and lands; a critical battery lands; leaving the vehicle's own geofence
holds; SET_POSITION_TARGET_LOCAL_NED in ``MAV_FRAME_LOCAL_NED`` only (other frames are rejected).
Faults, callable from any thread: :meth:`drop_link`, :meth:`set_battery`, :meth:`pilot_set_mode`,
:meth:`set_packet_loss`; packet loss and latency on both directions; MAVLink 2 signing that can be
required (unsigned or wrongly signed packets are then ignored, counted and reported in STATUSTEXT).
Not modelled: attitude dynamics, wind, GPS/EKF errors, PX4 preflight checks, parameters over MAVLink,
missions, RC input and the exact failsafe fall-backs. :meth:`step_offline` advances the physics in
simulated time (no sockets) so long flights can be checked in seconds.

It binds to 127.0.0.1 only and every loop is bounded.
"""

from __future__ import annotations

import collections
import heapq
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sb3_worldvln.envs.mavlink import modes
from sb3_worldvln.envs.mavlink.transport import (
    bound_port,
    open_connection,
    parse_uri,
    read_messages,
    setup_signing,
    signing_key,
)

_LOOPBACK = ("127.0.0.1", "localhost")
_HOME_LAT, _HOME_LON = 47.397742, 8.545594  # PX4 SITL's default home
_EARTH_R = 6_378_137.0
_FORCE_DISARM = 21196
_POS_IGNORE = 0b111
_VEL_IGNORE = 0b111 << 3
_YAW_IGNORE = 1 << 10
_YAW_RATE_IGNORE = 1 << 11
_SENSORS = 1 | 2 | 4 | 8 | 32  # gyro, accel, mag, baro, GPS


@dataclass
class SimVehicleConfig:
    """Settings of a :class:`SimVehicle`.

    :param flavour: ``"px4"`` or ``"ardupilot"`` (HEARTBEAT autopilot type and mode numbers).
    :param uri: ``udpin://127.0.0.1:PORT`` (wait for a companion to send first; port 0 picks a free
        one) or ``udpout://127.0.0.1:PORT`` (send to a listening companion, as PX4 SITL does to 14540).
    :param system_id: MAVLink system id of the vehicle (1 to 255).
    :param rate_hz: physics and I/O loop rate, Hz (10 to 500).
    :param max_speed_m_s, max_vertical_speed_m_s: speed limits, m/s (> 0).
    :param max_accel_m_s2: acceleration limit, m/s^2 (> 0).
    :param max_yaw_rate_deg_s: yaw rate limit, deg/s (> 0).
    :param lenient: the older forgiving behaviour (see the module docstring) instead of the documented one.
    :param home_amsl_m: altitude of home above mean sea level, metres (PX4 SITL's default home: 488 m).
    :param mis_takeoff_alt_m: PX4 ``MIS_TAKEOFF_ALT``: default and minimum takeoff height above home, m.
    :param land_speed_m_s: descent speed in LAND and RTL, m/s (> 0).
    :param fence_radius_m, fence_max_altitude_m: the vehicle's own cylinder fence around home.
    :param offboard_min_rate_hz: setpoint rate needed to enter OFFBOARD (PX4: 2 Hz).
    :param offboard_min_stream_s: how long the stream must have run before OFFBOARD is accepted (PX4: 1 s).
    :param offboard_loss_timeout_s: setpoint silence after which OFFBOARD fails safe (PX4's
        ``COM_OF_LOSS_T``); None: 1.0 s, or 0.5 s when lenient.
    :param offboard_loss_mode: the mode an offboard loss switches to (``COM_OBL_RC_ACT``; Hold here).
    :param position_gain: position loop gain, 1/s (PX4 ``MPC_XY_P`` is about 1).
    :param velocity_time_constant_s: velocity loop time constant, s (the inertia; 0 for none).
    :param auto_disarm_s: armed on the ground for this long without taking off disarms (PX4
        ``COM_DISARM_PRFLT``); 0 disables.
    :param packet_loss: probability of dropping each packet, each direction (0 to 0.9).
    :param latency_s: one-way delay added to each packet, seconds (0 to 2).
    :param signing_key: MAVLink 2 signing secret (see :func:`~.transport.signing_key`), or None.
    :param require_signing: with a key, ignore every unsigned or wrongly signed packet.
    :param battery_pct: initial battery, percent; ``battery_drain_pct_per_min`` while armed.
    :param battery_critical_pct: below this the vehicle lands by itself.
    :param seed: seeds the packet-loss draws.
    """

    flavour: str = "px4"
    uri: str = "udpin://127.0.0.1:0"
    system_id: int = 1
    rate_hz: float = 50.0
    max_speed_m_s: float = 5.0
    max_vertical_speed_m_s: float = 2.0
    max_accel_m_s2: float = 4.0
    max_yaw_rate_deg_s: float = 120.0
    lenient: bool = False
    home_amsl_m: float = 488.0
    mis_takeoff_alt_m: float = 2.5
    land_speed_m_s: float = 1.0
    fence_radius_m: float = 100.0
    fence_max_altitude_m: float = 50.0
    offboard_min_rate_hz: float = 2.0
    offboard_min_stream_s: float = 1.0
    offboard_loss_timeout_s: float | None = None
    offboard_loss_mode: str = "HOLD"
    position_gain: float = 1.8
    velocity_time_constant_s: float = 0.25
    auto_disarm_s: float = 10.0
    packet_loss: float = 0.0
    latency_s: float = 0.0
    signing_key: str | bytes | None = None
    require_signing: bool = False
    battery_pct: float = 100.0
    battery_drain_pct_per_min: float = 1.0
    battery_critical_pct: float = 5.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.flavour not in modes.FLAVOURS:
            raise ValueError(f"flavour={self.flavour!r} is not valid; choose one of {modes.FLAVOURS}")
        ep = parse_uri(self.uri)
        if ep.scheme not in ("udpin", "udpout") or ep.host not in _LOOPBACK:
            raise ValueError(f"uri={self.uri!r}: the simulated vehicle serves udpin:// or udpout:// on "
                             "127.0.0.1 only")
        if not 1 <= self.system_id <= 255:
            raise ValueError(f"system_id={self.system_id} is out of range; valid: 1 to 255")
        if not 10 <= self.rate_hz <= 500:
            raise ValueError(f"rate_hz={self.rate_hz} is out of range; valid: 10 to 500")
        for name in ("max_speed_m_s", "max_vertical_speed_m_s", "max_accel_m_s2", "max_yaw_rate_deg_s",
                     "mis_takeoff_alt_m", "land_speed_m_s", "fence_radius_m", "fence_max_altitude_m",
                     "offboard_min_rate_hz", "offboard_min_stream_s", "position_gain"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be > 0")
        if self.offboard_loss_timeout_s is None:
            self.offboard_loss_timeout_s = 0.5 if self.lenient else 1.0
        if not self.offboard_loss_timeout_s > 0:
            raise ValueError(f"offboard_loss_timeout_s={self.offboard_loss_timeout_s!r} must be > 0")
        if not 0 <= self.velocity_time_constant_s <= 2:
            raise ValueError(f"velocity_time_constant_s={self.velocity_time_constant_s} is out of range; "
                             "valid: 0 to 2")
        modes.encode_mode(self.flavour, self.offboard_loss_mode)
        if not 0 <= self.packet_loss <= 0.9:
            raise ValueError(f"packet_loss={self.packet_loss} is out of range; valid: 0 to 0.9")
        if not 0 <= self.latency_s <= 2:
            raise ValueError(f"latency_s={self.latency_s} is out of range; valid: 0 to 2")
        if self.require_signing and self.signing_key is None:
            raise ValueError("require_signing=True needs a signing_key")
        if not 0 <= self.battery_pct <= 100:
            raise ValueError(f"battery_pct={self.battery_pct} is out of range; valid: 0 to 100")


@dataclass
class SimStats:
    """What the vehicle saw, for tests: counts and extremes since start."""

    fence_breaches: int = 0
    max_horizontal_distance_m: float = 0.0
    max_altitude_m: float = 0.0
    rejected_packets: int = 0  # unsigned / wrongly signed / corrupt
    rejected_setpoints: int = 0  # wrong frame or non-finite
    setpoints: int = 0
    commands: collections.Counter = field(default_factory=collections.Counter)
    mode_history: list = field(default_factory=list)


class _DelayedWriter:
    """Stands in for the connection as pymavlink's ``file``: packets go through loss and delay."""

    def __init__(self, vehicle: SimVehicle) -> None:
        self.vehicle = vehicle

    def write(self, buf: bytes) -> None:
        self.vehicle._enqueue_out(bytes(buf))


class SimVehicle:
    """A simulated vehicle; run it in a thread (:meth:`start` / :meth:`stop`, or ``with``) or in the
    foreground (:meth:`run`). ``port`` is the bound UDP port (udpin) or the destination (udpout).

    Pose convention: LOCAL_NED (north, east, down) metres and yaw clockwise from north, radians.
    """

    def __init__(self, config: SimVehicleConfig | None = None) -> None:
        self.config = config or SimVehicleConfig()
        c = self.config
        self._conn = open_connection(c.uri, source_system=c.system_id, source_component=1)
        ep = parse_uri(c.uri)
        self.port = bound_port(self._conn) if ep.scheme == "udpin" else ep.port
        if c.signing_key is not None:
            setup_signing(self._conn, signing_key(c.signing_key), accept_unsigned=not c.require_signing)
        self._send_file = self._conn.mav.file
        self._conn.mav.file = _DelayedWriter(self)
        self._rng = np.random.default_rng(c.seed)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._out: list = []  # heap of (release_time, seq, bytes)
        self._in: list = []  # heap of (release_time, seq, message)
        self._seq = 0
        self._boot = time.monotonic()
        self.stats = SimStats()
        # vehicle state, LOCAL_NED
        self.position = np.zeros(3)
        self.velocity = np.zeros(3)
        self.yaw = 0.0
        self.yaw_rate = 0.0
        self.armed = False
        self.mode = "HOLD"
        self.battery_pct = float(c.battery_pct)
        self._hold = np.zeros(3)
        self._hold_yaw = 0.0
        self._sp_pos: np.ndarray | None = None
        self._sp_vel: np.ndarray | None = None
        self._sp_yaw: float | None = None
        self._sp_yaw_rate: float | None = None
        self._sp_times: collections.deque = collections.deque(maxlen=64)
        self._stream_since = -math.inf  # start of the current unbroken setpoint stream
        self._takeoff_alt = c.mis_takeoff_alt_m
        self._rtl_phase = 0
        self._armed_since = 0.0
        self._in_fence = True
        self._link_down_until = 0.0
        self._last = {"hb": 0.0, "pos": 0.0, "gpos": 0.0, "slow": 0.0, "reject_text": 0.0}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> SimVehicle:
        """Run the vehicle in a daemon thread."""
        if self._thread is not None:
            raise RuntimeError("SimVehicle already started")
        self._thread = threading.Thread(target=self.run, name=f"sim-vehicle-{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop (bounded: joins for at most 2 s) and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._conn.close()

    def __enter__(self) -> SimVehicle:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def run(self, duration_s: float | None = None) -> None:
        """Run the loop in this thread until :meth:`stop` (or for ``duration_s`` seconds)."""
        dt = 1.0 / self.config.rate_hz
        end = None if duration_s is None else time.monotonic() + duration_s
        next_tick = time.monotonic()
        while not self._stop.is_set() and (end is None or time.monotonic() < end):
            now = time.monotonic()
            with self._lock:
                self._receive(now)
                self._step(dt, now)
                self._telemetry(now)
                self._flush_out(now)
            next_tick += dt
            delay = next_tick - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_tick = time.monotonic()

    # ------------------------------------------------------------------ faults (any thread)
    def drop_link(self, duration_s: float) -> None:
        """Silently drop every packet, both ways, for ``duration_s`` seconds."""
        with self._lock:
            self._link_down_until = time.monotonic() + float(duration_s)

    def restore_link(self) -> None:
        with self._lock:
            self._link_down_until = 0.0

    def set_battery(self, pct: float) -> None:
        """Jump the battery to ``pct`` percent (a sudden sag)."""
        with self._lock:
            self.battery_pct = float(np.clip(pct, 0.0, 100.0))

    def set_packet_loss(self, p: float) -> None:
        with self._lock:
            self.config.packet_loss = float(np.clip(p, 0.0, 0.9))

    def pilot_set_mode(self, name: str) -> None:
        """A pilot flips the mode switch on the RC (no companion involved)."""
        modes.encode_mode(self.config.flavour, name)
        with self._lock:
            self._set_mode(name, reason="pilot")

    def snapshot(self) -> dict:
        """A consistent copy of the state: ``position`` (3,) NED, ``velocity`` (3,), ``yaw`` (NED rad),
        ``armed``, ``mode``, ``landed``, ``battery_pct``."""
        with self._lock:
            return {"position": self.position.copy(), "velocity": self.velocity.copy(), "yaw": self.yaw,
                    "armed": self.armed, "mode": self.mode, "landed": self._on_ground(),
                    "battery_pct": self.battery_pct}

    def step_offline(self, dt: float, now: float, setpoint: np.ndarray | None = None) -> None:
        """Advance the physics by ``dt`` seconds of simulated time (clock ``now``, seconds) without any
        I/O, as if ``setpoint`` (4,) north, east, down, yaw_ned had just arrived as a position + yaw
        SET_POSITION_TARGET_LOCAL_NED. For checking long flights faster than real time; do not mix
        with :meth:`start`."""
        with self._lock:
            if setpoint is not None:
                sp = np.asarray(setpoint, dtype=np.float64)
                self._note_setpoint(now)
                self._sp_pos, self._sp_vel, self._sp_yaw = sp[:3].copy(), None, float(sp[3])
            self._step(dt, now)

    # ------------------------------------------------------------------ I/O
    def _link_down(self, now: float) -> bool:
        return now < self._link_down_until

    def _enqueue_out(self, buf: bytes) -> None:
        now = time.monotonic()
        if self._link_down(now) or self._rng.random() < self.config.packet_loss:
            return
        self._seq += 1
        heapq.heappush(self._out, (now + self.config.latency_s, self._seq, buf))

    def _flush_out(self, now: float) -> None:
        while self._out and self._out[0][0] <= now:
            self._send_file.write(heapq.heappop(self._out)[2])

    def _receive(self, now: float) -> None:
        for msg in read_messages(self._conn):
            if self._link_down(now) or self._rng.random() < self.config.packet_loss:
                continue
            self._seq += 1
            heapq.heappush(self._in, (now + self.config.latency_s, self._seq, msg))
        while self._in and self._in[0][0] <= now:
            self._handle(heapq.heappop(self._in)[2], now)

    def _handle(self, msg, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            if "signature" in str(getattr(msg, "reason", "")).lower():
                self.stats.rejected_packets += 1
                if now - self._last["reject_text"] > 1.0:
                    self._last["reject_text"] = now
                    self._text(mavlink.MAV_SEVERITY_WARNING, "Rejected unsigned or badly signed packet")
            return
        if msg.get_srcSystem() == self.config.system_id and msg.get_srcComponent() == 1:
            return  # our own echo; a companion may share our system id (MAVSDK's does) on another component
        if kind == "COMMAND_LONG":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            self._command(msg, msg.command, p, msg.target_system)
        elif kind == "COMMAND_INT":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
            self._command(msg, msg.command, p, msg.target_system)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg, now)

    def _ack(self, msg, command: int, result: int) -> None:
        self._conn.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _text(self, severity: int, text: str) -> None:
        self._conn.mav.statustext_send(severity, text.encode()[:50])

    # ------------------------------------------------------------------ commands
    def _command(self, msg, command: int, p: list, target_system: int) -> None:
        if target_system not in (0, self.config.system_id):
            return
        self.stats.commands[command] += 1
        handler = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: lambda p: self._cmd_mode_if_armed("LAND"),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p: self._cmd_mode_if_armed("RTL"),
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p: self._send_version(),
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: lambda p: mavlink.MAV_RESULT_ACCEPTED,
        }.get(command)
        result = mavlink.MAV_RESULT_UNSUPPORTED if handler is None else handler(p)
        self._ack(msg, command, result)

    def _cmd_arm(self, p: list) -> int:
        if _finite(p[0]) and p[0] >= 0.5:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if self.mode in ("LAND", "RTL") or not self._on_ground():
                self._text(mavlink.MAV_SEVERITY_CRITICAL, f"Arming denied: in {self.mode}")
                return mavlink.MAV_RESULT_DENIED
            if self.battery_pct <= self.config.battery_critical_pct:
                self._text(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: battery low")
                return mavlink.MAV_RESULT_DENIED
            px4_offboard = self.mode == "OFFBOARD" and self.config.flavour == "px4"
            if px4_offboard and not self._setpoint_stream_ok(time.monotonic()):
                return mavlink.MAV_RESULT_DENIED
            self.armed = True
            self._armed_since = time.monotonic()
            self._hold, self._hold_yaw = self.position.copy(), self.yaw
            self._text(mavlink.MAV_SEVERITY_INFO, "Armed")
            self._extra_heartbeat()
            return mavlink.MAV_RESULT_ACCEPTED
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if not self._on_ground() and not (_finite(p[1]) and int(p[1]) == _FORCE_DISARM):
            self._text(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return mavlink.MAV_RESULT_DENIED
        self._disarm("commanded")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, p: list) -> int:
        name = modes.decode_set_mode_params(self.config.flavour, p[1], p[2])
        if name.startswith("UNKNOWN") or name == "MISSION":
            return mavlink.MAV_RESULT_UNSUPPORTED
        if name == "OFFBOARD":
            if self.config.flavour == "px4" and not self._setpoint_stream_ok(time.monotonic()):
                self._text(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        elif name in ("LAND", "RTL", "TAKEOFF") and not self.armed:
            return mavlink.MAV_RESULT_DENIED
        if name == "TAKEOFF":
            self._takeoff_alt = self.config.mis_takeoff_alt_m
        self._set_mode(name, reason="command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_takeoff(self, p: list) -> int:
        if not self.armed:
            self._text(mavlink.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            return mavlink.MAV_RESULT_DENIED
        if self.config.flavour == "ardupilot" and self.mode != "OFFBOARD":
            return mavlink.MAV_RESULT_DENIED  # ArduCopter takes off only in GUIDED
        self._takeoff_alt = float(min(self._takeoff_height(p[6]), self.config.fence_max_altitude_m))
        if self.config.flavour == "px4":
            self._set_mode("TAKEOFF", reason="command")
        else:
            self._sp_pos = np.array([self.position[0], self.position[1], -self._takeoff_alt])
            self._sp_vel = None
        self._armed_since = time.monotonic()
        return mavlink.MAV_RESULT_ACCEPTED

    def _takeoff_height(self, param7) -> float:
        """Height above home that a NAV_TAKEOFF's param7 asks for, as the flavour reads it."""
        c = self.config
        if not _finite(param7):
            return c.mis_takeoff_alt_m
        if c.lenient or c.flavour == "ardupilot":
            return float(param7) if param7 > 0.5 else c.mis_takeoff_alt_m  # relative to home
        height = float(param7) - c.home_amsl_m  # PX4: AMSL
        if height < c.mis_takeoff_alt_m:
            self._text(mavlink.MAV_SEVERITY_CRITICAL, f"Using minimum takeoff altitude: {c.mis_takeoff_alt_m:.2f} m")
            height = c.mis_takeoff_alt_m
        return height

    def _cmd_mode_if_armed(self, name: str) -> int:
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED
        self._set_mode(name, reason="command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: list) -> int:
        msg_id = int(p[0]) if _finite(p[0]) else -1
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._send_version()
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            self._send_home()
            return mavlink.MAV_RESULT_ACCEPTED
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self._send_heartbeat()
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_DENIED

    # ------------------------------------------------------------------ setpoints
    def _setpoint(self, msg, now: float) -> None:
        if msg.target_system not in (0, self.config.system_id):
            return
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            self.stats.rejected_setpoints += 1
            if now - self._last["reject_text"] > 1.0:
                self._last["reject_text"] = now
                self._text(mavlink.MAV_SEVERITY_WARNING, f"Setpoint frame {msg.coordinate_frame} unsupported")
            return
        mask = msg.type_mask
        pos = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        vel = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        use_pos = (mask & _POS_IGNORE) != _POS_IGNORE
        use_vel = (mask & _VEL_IGNORE) != _VEL_IGNORE
        bad_vel = not use_pos and use_vel and not np.isfinite(vel).all()
        if (use_pos and not np.isfinite(pos).all()) or bad_vel:
            self.stats.rejected_setpoints += 1
            return
        self._note_setpoint(now)
        self._sp_pos = pos if use_pos else None
        self._sp_vel = vel if (use_vel and not use_pos) else None
        self._sp_yaw = float(msg.yaw) if not mask & _YAW_IGNORE and _finite(msg.yaw) else None
        self._sp_yaw_rate = (float(msg.yaw_rate) if not mask & _YAW_RATE_IGNORE and _finite(msg.yaw_rate)
                             else None)

    def _note_setpoint(self, now: float) -> None:
        """Count a setpoint; a gap longer than the minimum rate allows starts a new stream."""
        self.stats.setpoints += 1
        if not self._sp_times or now - self._sp_times[-1] > 1.0 / self.config.offboard_min_rate_hz:
            self._stream_since = now
        self._sp_times.append(now)

    def _setpoint_stream_ok(self, now: float) -> bool:
        c = self.config
        window = 1.0
        recent = [t for t in self._sp_times if now - t <= window]
        gap_ok = bool(recent) and now - recent[-1] <= 1.0 / c.offboard_min_rate_hz
        rate_ok = gap_ok and len(recent) > c.offboard_min_rate_hz * window
        return rate_ok and (c.lenient or now - self._stream_since > c.offboard_min_stream_s)

    # ------------------------------------------------------------------ state machine and physics
    def _on_ground(self) -> bool:
        return self.position[2] > -0.05 and self.velocity[2] >= -0.05 and self.mode != "TAKEOFF"

    def _set_mode(self, name: str, reason: str) -> None:
        if name == self.mode:
            return
        self.mode = name
        self.stats.mode_history.append((name, reason))
        if name in ("HOLD", "RTL") or name in modes.PILOT_MODES:
            self._hold, self._hold_yaw = self.position.copy(), self.yaw
            self._rtl_phase = 0
        if name == "OFFBOARD" and self._sp_pos is None and self._sp_vel is None:
            self._sp_pos = self.position.copy()
        self._extra_heartbeat()

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.velocity[:] = 0.0
        self._text(mavlink.MAV_SEVERITY_INFO, f"Disarmed ({why})")
        if self.mode in ("LAND", "RTL", "TAKEOFF"):
            self._set_mode("HOLD", reason="landed")
        self._extra_heartbeat()

    def _targets(self, now: float) -> tuple[np.ndarray | None, np.ndarray | None, float | None]:
        """(target position or None, target velocity or None, target yaw or None) for this mode."""
        c = self.config
        if self.mode == "OFFBOARD":
            if self._sp_vel is not None:
                return None, self._sp_vel, self._sp_yaw
            return (self._sp_pos if self._sp_pos is not None else self._hold), None, self._sp_yaw
        if self.mode == "TAKEOFF":
            return np.array([self._hold[0], self._hold[1], -self._takeoff_alt]), None, self._hold_yaw
        if self.mode == "LAND":
            return None, np.array([0.0, 0.0, c.land_speed_m_s]), None
        if self.mode == "RTL":
            rtl_alt = max(-self._hold[2], c.mis_takeoff_alt_m)
            if self._rtl_phase == 0:
                target = np.array([self._hold[0], self._hold[1], -rtl_alt])
            else:
                target = np.array([0.0, 0.0, -rtl_alt])
            if np.linalg.norm(self.position - target) < 0.2:
                self._rtl_phase += 1
                if self._rtl_phase >= 2:
                    self._set_mode("LAND", reason="rtl")
            return target, None, None
        return self._hold, None, self._hold_yaw

    def _step(self, dt: float, now: float) -> None:
        c = self.config
        if self.armed:
            self.battery_pct = max(0.0, self.battery_pct - c.battery_drain_pct_per_min * dt / 60.0)
            critical = self.battery_pct <= c.battery_critical_pct
            if critical and self.mode != "LAND" and not self._on_ground():
                self._text(mavlink.MAV_SEVERITY_EMERGENCY, "Battery critical: landing")
                self._set_mode("LAND", reason="battery")
        if self.mode == "OFFBOARD" and c.flavour == "px4":
            last = self._sp_times[-1] if self._sp_times else -math.inf
            if now - last > c.offboard_loss_timeout_s:
                self._text(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, holding")
                self._set_mode(c.offboard_loss_mode, reason="offboard_loss")
        if not self.armed:  # motors off: on the ground (a disarm in the air drops it)
            self.velocity[:] = 0.0
            self.position[2] = 0.0
            return
        target, v_target, yaw_target = self._targets(now)
        inertia = not c.lenient and c.velocity_time_constant_s > 0
        if target is not None:
            err = target - self.position
            v_target = c.position_gain * err if inertia else self._approach_velocity(err)
        v_target = v_target.copy()
        # scalar math: this runs every physics step, thousands of times a second offline
        h = math.hypot(v_target[0], v_target[1])
        if h > c.max_speed_m_s:
            v_target[:2] *= c.max_speed_m_s / h
        v_target[2] = min(max(v_target[2], -c.max_vertical_speed_m_s), c.max_vertical_speed_m_s)
        dv = v_target - self.velocity
        if inertia:  # first-order velocity loop: the vehicle lags and can overshoot
            dv *= min(1.0, dt / c.velocity_time_constant_s)
        n = math.sqrt(float(dv @ dv))
        if n > c.max_accel_m_s2 * dt:
            dv *= c.max_accel_m_s2 * dt / n
        self.velocity += dv
        self.position += self.velocity * dt
        if self.position[2] > 0.0:  # the ground
            self.position[2] = 0.0
            self.velocity[2] = min(self.velocity[2], 0.0)
            self.velocity[:2] = 0.0
        max_rate = math.radians(c.max_yaw_rate_deg_s)
        if yaw_target is None and self.mode == "OFFBOARD" and self._sp_yaw_rate is not None:
            self.yaw_rate = min(max(float(self._sp_yaw_rate), -max_rate), max_rate)
        elif yaw_target is not None:
            err = math.remainder(yaw_target - self.yaw, 2 * math.pi)
            self.yaw_rate = min(max(3.0 * err, -max_rate), max_rate)
        else:
            self.yaw_rate = 0.0
        self.yaw = math.remainder(self.yaw + self.yaw_rate * dt, 2 * math.pi)
        self._mode_progress(now)
        self._check_fence()

    def _approach_velocity(self, err: np.ndarray) -> np.ndarray:
        """Velocity toward ``err`` that brakes in time: |v| = min(kp d, sqrt(2 a d)) per axis group."""
        out = np.zeros(3)
        a = self.config.max_accel_m_s2
        d = np.linalg.norm(err[:2])
        if d > 1e-6:
            out[:2] = err[:2] / d * min(2.0 * d, math.sqrt(2 * 0.8 * a * d))
        dz = abs(err[2])
        if dz > 1e-6:
            out[2] = math.copysign(min(2.0 * dz, math.sqrt(2 * 0.8 * a * dz)), err[2])
        return out

    def _mode_progress(self, now: float) -> None:
        c = self.config
        if self.mode == "TAKEOFF" and abs(self.position[2] + self._takeoff_alt) < 0.1:
            self._text(mavlink.MAV_SEVERITY_INFO, "Takeoff complete")
            self._set_mode("HOLD", reason="takeoff_done")
        elif self.mode == "LAND" and self.position[2] > -0.02:
            self._text(mavlink.MAV_SEVERITY_INFO, "Landing detected")
            self._disarm("landed")
        elif self._on_ground() and c.auto_disarm_s > 0 and now - self._armed_since > c.auto_disarm_s:
            self._disarm("auto disarm on ground")

    def _check_fence(self) -> None:
        c = self.config
        horizontal = math.hypot(self.position[0], self.position[1])
        altitude = float(-self.position[2])
        self.stats.max_horizontal_distance_m = max(self.stats.max_horizontal_distance_m, horizontal)
        self.stats.max_altitude_m = max(self.stats.max_altitude_m, altitude)
        inside = horizontal <= c.fence_radius_m and altitude <= c.fence_max_altitude_m
        if not inside and self._in_fence:
            self.stats.fence_breaches += 1
            self._text(mavlink.MAV_SEVERITY_CRITICAL, "Geofence violated: holding")
            self._set_mode("HOLD", reason="geofence")
        self._in_fence = inside

    # ------------------------------------------------------------------ telemetry
    def _boot_ms(self, now: float) -> int:
        return int((now - self._boot) * 1000) & 0xFFFFFFFF

    def _extra_heartbeat(self) -> None:
        """A HEARTBEAT right after a change: only when lenient (autopilots keep their 1 Hz)."""
        if self.config.lenient:
            self._send_heartbeat()

    def _send_heartbeat(self) -> None:
        c = self.config
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode not in modes.PILOT_MODES:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        self._conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, modes.AUTOPILOT_TYPE[c.flavour], base,
                                      modes.encode_mode(c.flavour, self.mode), status)
        self._last["hb"] = time.monotonic()

    def _send_version(self) -> int:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
        self._conn.mav.autopilot_version_send(caps, 0x01000000, 0, 0, 0, bytes(8), bytes(8), bytes(8),
                                              0, 0, self.config.system_id)
        return mavlink.MAV_RESULT_ACCEPTED

    def _send_home(self) -> None:
        self._conn.mav.home_position_send(int(_HOME_LAT * 1e7), int(_HOME_LON * 1e7), self._home_mm(), 0.0, 0.0, 0.0,
                                          [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def _home_mm(self) -> int:
        return int(round(self.config.home_amsl_m * 1000))

    def _telemetry(self, now: float) -> None:
        mav = self._conn.mav
        t = self._boot_ms(now)
        if now - self._last["hb"] >= 1.0:
            self._send_heartbeat()
        if now - self._last["pos"] >= 1 / 30:
            self._last["pos"] = now
            p, v = self.position, self.velocity
            mav.local_position_ned_send(t, *(float(x) for x in p), *(float(x) for x in v))
            mav.attitude_send(t, 0.0, 0.0, float(self.yaw), 0.0, 0.0, float(self.yaw_rate))
        if now - self._last["gpos"] >= 0.2:
            self._last["gpos"] = now
            lat = _HOME_LAT + math.degrees(self.position[0] / _EARTH_R)
            lon = _HOME_LON + math.degrees(self.position[1] / (_EARTH_R * math.cos(math.radians(_HOME_LAT))))
            rel_mm = int(-self.position[2] * 1000)
            hdg = int(math.degrees(self.yaw) * 100) % 36000
            mav.global_position_int_send(t, int(lat * 1e7), int(lon * 1e7), rel_mm + self._home_mm(), rel_mm,
                                         *(int(x * 100) for x in self.velocity), hdg)
        if now - self._last["slow"] >= 0.5:
            self._last["slow"] = now
            if not self.armed or self._on_ground():
                landed = mavlink.MAV_LANDED_STATE_ON_GROUND
            elif self.mode == "TAKEOFF":
                landed = mavlink.MAV_LANDED_STATE_TAKEOFF
            elif self.mode == "LAND":
                landed = mavlink.MAV_LANDED_STATE_LANDING
            else:
                landed = mavlink.MAV_LANDED_STATE_IN_AIR
            mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_MC, landed)
            volts = int((14.0 + 2.8 * self.battery_pct / 100.0) * 1000)
            mav.sys_status_send(_SENSORS, _SENSORS, _SENSORS, 300, volts, -1, int(self.battery_pct),
                                0, 0, 0, 0, 0, 0)


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)
