"""One MAVLink connection to one vehicle, owned by one I/O thread.

The I/O thread is the only code that touches the socket. Each loop (``loop_hz``) it drains telemetry
into a thread-safe :class:`VehicleState`, runs the tick hooks (the safety supervisor), sends the
companion HEARTBEAT at 1 Hz, sends queued commands and streams the position setpoint at
``setpoint_hz`` with a speed ramp toward the current goal. Other threads talk to it through
:meth:`set_goal`, :meth:`hold`, :meth:`command` (blocking, COMMAND_ACK with retries),
:meth:`set_mode` (confirmed from HEARTBEAT), :meth:`enter_offboard` (the pre-stream PX4 needs, then
OFFBOARD/GUIDED with a bounded retry) and :meth:`send_command_nowait` (for the supervisor, which runs
inside the I/O thread and must never block).

Autopilots send HEARTBEAT at 1 Hz and nothing extra on a change, so a mode or arming change shows
up to a second after its COMMAND_ACK: confirmations wait at least :data:`CONFIRM_WAIT_S` per attempt.
A refusal's :class:`CommandError` quotes the STATUSTEXT the vehicle sent around it (PX4 explains
there why), and a missing COMMAND_ACK or HEARTBEAT on a link signed on one side only (either side)
says so.

Setpoints are absolute ``MAV_FRAME_LOCAL_NED`` position + yaw: PX4 rejects BODY_OFFSET_NED and
ArduPilot re-applies offsets when a setpoint is resent, so body-frame goals are converted on this side
(:mod:`.geometry`).
"""

from __future__ import annotations

import collections
import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sb3_worldvln.envs.mavlink import modes
from sb3_worldvln.envs.mavlink.transport import open_connection, read_messages, setup_signing, signing_key

_POSITION_YAW_MASK = (0b111 << 3) | (0b111 << 6) | (1 << 11)  # use position + yaw only


class CommandError(RuntimeError):
    """A command was refused by the vehicle (``result`` is its MAV_RESULT) or never acknowledged
    (``result`` is None)."""

    def __init__(self, message: str, result: int | None = None) -> None:
        super().__init__(message)
        self.result = result


# Mode/arming commands are re-sent this many times while HEARTBEAT does not show their effect.
_CONFIRM_ATTEMPTS = 3
HEARTBEAT_PERIOD_S = 1.0
"""The autopilots' HEARTBEAT period (MAVLink's heartbeat microservice: 1 Hz)."""
CONFIRM_WAIT_S = 1.5 * HEARTBEAT_PERIOD_S
"""Shortest wait for a HEARTBEAT confirming a change: one period plus transport jitter."""
_TEXT_WAIT_S = 0.3  # a refusal's STATUSTEXT can follow its COMMAND_ACK by a few loops


@dataclass
class LinkConfig:
    """Settings of a :class:`MAVLinkLink`.

    :param uri: connection URI (see :mod:`.transport`).
    :param source_system, source_component: our MAVLink ids (default: a companion computer, 245/191).
    :param target_system: the vehicle's system id; 0 takes the first autopilot HEARTBEAT's.
    :param signing_key: MAVLink 2 signing secret (hex key or passphrase), or None to not sign.
    :param connect_timeout_s: how long :meth:`MAVLinkLink.connect` waits for the vehicle's HEARTBEAT.
    :param loop_hz: I/O loop rate, Hz (50 to 1000).
    :param setpoint_hz: setpoint streaming rate, Hz (10 to 100; PX4 needs > 2 Hz).
    :param max_speed_m_s: speed the setpoint moves toward the goal at, m/s (the speed limit).
    :param accel_m_s2: ramp of that speed, m/s^2 (start and stop smoothly).
    :param max_yaw_rate_deg_s: rate the setpoint yaw turns at, deg/s.
    :param command_timeout_s, command_retries: per-attempt COMMAND_ACK wait and re-sends.
    """

    uri: str
    source_system: int = 245
    source_component: int = 191
    target_system: int = 0
    signing_key: str | bytes | None = None
    connect_timeout_s: float = 5.0
    loop_hz: float = 100.0
    setpoint_hz: float = 20.0
    max_speed_m_s: float = 1.0
    accel_m_s2: float = 1.0
    max_yaw_rate_deg_s: float = 45.0
    command_timeout_s: float = 0.5
    # At 20% loss each way an attempt fails 36% of the time: 6 re-sends lose a command ~0.1% of the time.
    command_retries: int = 6

    def __post_init__(self) -> None:
        if not 1 <= self.source_system <= 255:
            raise ValueError(f"source_system={self.source_system} is out of range; valid: 1 to 255")
        if not 0 <= self.target_system <= 255:
            raise ValueError(f"target_system={self.target_system} is out of range; valid: 0 to 255")
        if not 0.1 <= self.connect_timeout_s <= 120:
            raise ValueError(f"connect_timeout_s={self.connect_timeout_s} is out of range; valid: 0.1 to 120")
        if not 50 <= self.loop_hz <= 1000:
            raise ValueError(f"loop_hz={self.loop_hz} is out of range; valid: 50 to 1000")
        if not 10 <= self.setpoint_hz <= 100:
            raise ValueError(f"setpoint_hz={self.setpoint_hz} is out of range; valid: 10 to 100")
        for name in ("max_speed_m_s", "accel_m_s2", "max_yaw_rate_deg_s", "command_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be > 0")
        if not 0 <= self.command_retries <= 10:
            raise ValueError(f"command_retries={self.command_retries} is out of range; valid: 0 to 10")


@dataclass(frozen=True)
class VehicleState:
    """Latest telemetry. Times are ``time.monotonic()`` seconds at reception; NaN / -inf = never.

    ``position`` (3,) LOCAL_NED metres, ``velocity`` (3,) m/s, ``yaw`` radians clockwise from north.
    ``altitude_amsl`` / ``relative_altitude`` (GLOBAL_POSITION_INT) and ``home_amsl`` (HOME_POSITION)
    in metres; ``landed_state`` is EXTENDED_SYS_STATE's ``MAV_LANDED_STATE``.
    """

    @property
    def home_altitude_amsl(self) -> float:
        """Home's altitude above mean sea level, metres: HOME_POSITION's, else GLOBAL_POSITION_INT's
        altitude minus its height above home; NaN when neither has arrived."""
        if math.isfinite(self.home_amsl):
            return self.home_amsl
        return self.altitude_amsl - self.relative_altitude

    position: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    velocity: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    yaw: float = math.nan
    t_position: float = -math.inf
    t_attitude: float = -math.inf
    t_heartbeat: float = -math.inf
    t_any: float = -math.inf
    mode: str = "UNKNOWN"
    armed: bool = False
    flavour: str = ""
    landed_state: int = 0
    battery_pct: float = math.nan
    altitude_amsl: float = math.nan
    relative_altitude: float = math.nan
    home_amsl: float = math.nan
    position_jumps: int = 0

    @property
    def pose_ned(self) -> np.ndarray:
        """(4,) north, east, down, yaw_ned."""
        return np.array([*self.position, self.yaw])


class SetpointRamp:
    """The streamed setpoint's motion toward a goal: speed ramps up at ``accel_m_s2`` to
    ``max_speed_m_s`` and down so it stops on the goal; yaw turns at ``max_yaw_rate_deg_s``.

    ``setpoint`` and goals are (4,) north, east, down (metres), yaw_ned (radians).
    """

    def __init__(self, max_speed_m_s: float, accel_m_s2: float, max_yaw_rate_deg_s: float) -> None:
        self.max_speed, self.accel, self.yaw_rate = max_speed_m_s, accel_m_s2, math.radians(max_yaw_rate_deg_s)
        self.setpoint: np.ndarray | None = None
        self.speed = 0.0

    def reset(self, pose: np.ndarray) -> None:
        """Stand still at ``pose``."""
        self.setpoint, self.speed = np.array(pose, dtype=np.float64), 0.0

    def step(self, goal: np.ndarray, dt: float) -> np.ndarray:
        """Move the setpoint ``dt`` seconds toward ``goal``; returns a copy of it."""
        sp = self.setpoint
        delta = goal[:3] - sp[:3]
        d = math.sqrt(float(delta @ delta))
        self.speed = min(self.max_speed, self.speed + self.accel * dt, math.sqrt(2 * self.accel * d))
        if d > 1e-9:
            sp[:3] += delta / d * min(d, self.speed * dt)
        dyaw = math.remainder(goal[3] - sp[3], 2 * math.pi)
        step = self.yaw_rate * dt
        sp[3] = math.remainder(sp[3] + min(max(dyaw, -step), step), 2 * math.pi)
        return sp.copy()


class MAVLinkLink:
    """A connection to one vehicle. Use :meth:`connect` (or ``with``) before anything else."""

    def __init__(self, config: LinkConfig) -> None:
        self.config = config
        self._conn = open_connection(config.uri, config.source_system, config.source_component)
        if config.signing_key is not None:
            setup_signing(self._conn, signing_key(config.signing_key), accept_unsigned=False)
        self._lock = threading.Lock()
        self._state = VehicleState()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._outbox: collections.deque = collections.deque(maxlen=256)
        self._acks: dict[int, tuple[threading.Event, list]] = {}
        self._tick_hooks: list[Callable[[float, VehicleState], None]] = []
        self.statustexts: collections.deque = collections.deque(maxlen=100)
        self.target_system = config.target_system
        self.target_component = 1
        self.guard: Callable[[np.ndarray], np.ndarray | None] | None = None
        self.goal_locked = False
        # setpoint streaming (NED + yaw); only the I/O thread reads these after start
        self._streaming = False
        self._goal: np.ndarray | None = None
        self._ramp = SetpointRamp(config.max_speed_m_s, config.accel_m_s2, config.max_yaw_rate_deg_s)
        self.stream_started_at = math.inf  # when the first setpoint of the current stream went out
        self._hold_request = False
        self.last_hold_time = -math.inf
        self.setpoints_sent = 0
        self.setpoints_blocked = 0
        self._last_hb_sent = -math.inf
        self._last_sp_sent = -math.inf
        self.signing_rejects = 0  # packets that failed our signing check (pymavlink counts unsigned ones nowhere)

    # ------------------------------------------------------------------ lifecycle
    def connect(self) -> MAVLinkLink:
        """Start the I/O thread and wait for the vehicle's HEARTBEAT.

        :raises TimeoutError: no autopilot HEARTBEAT within ``connect_timeout_s`` (the link is closed).
        """
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"mavlink-{self.config.uri}", daemon=True)
            self._thread.start()
        deadline = time.monotonic() + self.config.connect_timeout_s
        while time.monotonic() < deadline:
            if self.state.flavour:
                return self
            time.sleep(0.01)
        self.close()
        hint = self._signing_hint() or ("; check that the vehicle is powered, the URI direction (udpin vs "
                                        "udpout) and port, and that both sides use the same signing key")
        raise TimeoutError(f"no autopilot HEARTBEAT on {self.config.uri} within "
                           f"{self.config.connect_timeout_s:.1f} s{hint}")

    def close(self) -> None:
        """Stop the I/O thread (joins for at most 2 s) and close the socket. Idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        with contextlib.suppress(OSError):
            self._conn.close()

    def __enter__(self) -> MAVLinkLink:
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def state(self) -> VehicleState:
        """A consistent snapshot of the latest telemetry."""
        with self._lock:
            return self._state

    def add_tick_hook(self, hook: Callable[[float, VehicleState], None]) -> None:
        """Call ``hook(now, state)`` from the I/O thread on every loop (it must not block)."""
        self._tick_hooks.append(hook)

    # ------------------------------------------------------------------ setpoints
    def start_streaming(self) -> None:
        """Stream setpoints holding the current measured pose (PX4 needs the stream before OFFBOARD).

        Waits up to ``connect_timeout_s`` for the first position: :meth:`connect` returns on the
        first HEARTBEAT, and the first LOCAL_POSITION_NED can come after it.

        :raises CommandError: no position telemetry within that time.
        """
        pose = self.wait_for(lambda s: np.isfinite(s.pose_ned).all(), self.config.connect_timeout_s,
                             "position telemetry before streaming setpoints").pose_ned
        with self._lock:
            self._goal = pose.copy()
            self._ramp.reset(pose)
            self.stream_started_at = math.inf
            self._streaming = True

    def stop_streaming(self) -> None:
        with self._lock:
            self._streaming = False

    @property
    def streaming(self) -> bool:
        return self._streaming

    def set_goal(self, goal_ned: np.ndarray) -> None:
        """Move the streamed setpoint toward ``goal_ned`` (4,) = north, east, down, yaw_ned at the ramp
        speed. Ignored while not streaming or while ``goal_locked`` (the safety supervisor holds)."""
        goal = np.asarray(goal_ned, dtype=np.float64).copy()
        if goal.shape != (4,) or not np.isfinite(goal).all():
            raise ValueError(f"goal must be 4 finite numbers (north, east, down, yaw), got {goal_ned!r}")
        with self._lock:
            if self._streaming and not self.goal_locked:
                self._goal = goal

    @property
    def goal(self) -> np.ndarray | None:
        with self._lock:
            return None if self._goal is None else self._goal.copy()

    def hold(self) -> None:
        """Freeze the setpoint at the current measured pose (or the last setpoint if telemetry is
        invalid); sent on the next I/O loop. Safe to call from any thread, hooks included."""
        with self._lock:
            self._hold_request = True

    # ------------------------------------------------------------------ commands
    def send_command_nowait(self, command: int, params: tuple = ()) -> None:
        """Queue a COMMAND_LONG without waiting for its ACK (for hooks inside the I/O thread)."""
        p = (list(params) + [0.0] * 7)[:7]
        self._outbox.append(lambda mav: mav.command_long_send(
            self.target_system, self.target_component, command, 0, *p))

    def request_mode_nowait(self, name: str) -> None:
        self.send_command_nowait(mavlink.MAV_CMD_DO_SET_MODE, modes.set_mode_params(self.state.flavour, name))

    def command(self, command: int, params: tuple = (), timeout_s: float | None = None,
                retries: int | None = None) -> int:
        """Send a COMMAND_LONG and wait for its COMMAND_ACK, re-sending on silence.

        :return: the MAV_RESULT (ACCEPTED = 0).
        :raises CommandError: no ACK after all attempts.
        """
        timeout_s = self.config.command_timeout_s if timeout_s is None else timeout_s
        retries = self.config.command_retries if retries is None else retries
        p = (list(params) + [0.0] * 7)[:7]
        for attempt in range(retries + 1):
            event, box = threading.Event(), []
            with self._lock:
                self._acks[command] = (event, box)
            self._outbox.append(lambda mav, a=attempt: mav.command_long_send(
                self.target_system, self.target_component, command, a, *p))
            if event.wait(timeout_s):
                return int(box[0])
            if not self.alive:
                break
        name = mavlink.enums["MAV_CMD"].get(command)
        raise CommandError(f"no COMMAND_ACK for {name.name if name else command} after {retries + 1} "
                           f"attempts of {timeout_s:.2f} s on {self.config.uri}{self._signing_hint()}")

    def _signing_hint(self) -> str:
        """Why the vehicle may seem silent when only one side signs, or the keys differ (empty when
        nothing suggests it): a keyless link sees signed packets, or a keyed link rejects packets."""
        if self.config.signing_key is None and self._conn.mav.signing.sig_count > 0:
            return ("; the vehicle signs its packets (MAVLink 2 signing) and this link has no signing key, so "
                    "the vehicle probably ignores our unsigned commands: pass the vehicle's signing_key")
        if self.config.signing_key is not None and self.signing_rejects > 0:
            return (f"; {self.signing_rejects} packets from the vehicle failed this link's MAVLink 2 signing "
                    "check (unsigned, or signed with another key): give the vehicle this signing key, or "
                    "connect without one")
        return ""

    def texts_since(self, t0: float) -> list[str]:
        """STATUSTEXT lines received at or after ``t0`` (``time.monotonic()`` seconds), oldest first."""
        return [text for t, _, text in list(self.statustexts) if t >= t0]

    def command_ok(self, command: int, params: tuple = (), what: str = "") -> None:
        """:meth:`command`, raising :class:`CommandError` unless the result is ACCEPTED; the error
        quotes the STATUSTEXT the vehicle sent from just before the command until just after the ACK."""
        t0 = time.monotonic() - _TEXT_WAIT_S
        result = self.command(command, params)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            names = mavlink.enums["MAV_RESULT"]
            name = names[result].name if result in names else result
            deadline = time.monotonic() + _TEXT_WAIT_S
            while not self.texts_since(t0) and time.monotonic() < deadline:
                time.sleep(0.01)
            texts = self.texts_since(t0)
            said = f"; the vehicle said: {' | '.join(repr(t) for t in texts)}" if texts else ""
            raise CommandError(f"{what or command} refused by the vehicle: {name}{said}", result)

    def set_mode(self, name: str, timeout_s: float = 3 * CONFIRM_WAIT_S) -> None:
        """Command mode ``name`` and wait until the vehicle's HEARTBEAT reports it.

        :raises CommandError: refused, not acknowledged, or not confirmed within ``timeout_s``.
        """
        self._command_confirmed(mavlink.MAV_CMD_DO_SET_MODE, modes.set_mode_params(self.state.flavour, name),
                                lambda s: s.mode == name, timeout_s, f"mode {name}")

    def arm(self, timeout_s: float = 3 * CONFIRM_WAIT_S) -> None:
        self._command_confirmed(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), lambda s: s.armed, timeout_s,
                                "arming")

    def _command_confirmed(self, command: int, params: tuple, confirmed: Callable[[VehicleState], bool],
                           timeout_s: float, what: str) -> None:
        """Send ``command`` until HEARTBEAT shows its effect: on a lossy link the ACK can arrive while
        the vehicle falls back (or the heartbeats that would show it are lost), so re-sending within
        the time budget is what a ground station does too."""
        deadline = time.monotonic() + timeout_s
        attempts = _CONFIRM_ATTEMPTS
        for attempt in range(attempts):
            self.command_ok(command, params, what=what)
            remaining = deadline - time.monotonic()
            try:
                wait = max(CONFIRM_WAIT_S, remaining / (attempts - attempt))
                self.wait_for(confirmed, wait, f"HEARTBEAT confirming {what}")
                return
            except CommandError:
                if attempt == attempts - 1:
                    raise

    def enter_offboard(self, prestream_s: float, retries: int = 3, retry_wait_s: float = 0.5) -> None:
        """Stream the hold setpoint for ``prestream_s`` seconds (PX4 accepts OFFBOARD only after more
        than 1 s of stream), then command OFFBOARD (ArduPilot: GUIDED) and wait for HEARTBEAT to show it,
        asking again up to ``retries`` times ``retry_wait_s`` apart while the vehicle answers
        ``MAV_RESULT_TEMPORARILY_REJECTED``.

        :raises CommandError: refused otherwise (quoting the vehicle's STATUSTEXT), or not confirmed.
        """
        if not self.streaming:
            self.start_streaming()
        self.wait_for(lambda s: math.isfinite(self.stream_started_at), self.config.connect_timeout_s,
                      "the first streamed setpoint")
        remaining = self.stream_started_at + prestream_s - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        for attempt in range(retries + 1):
            try:
                self.set_mode("OFFBOARD")
                return
            except CommandError as e:
                if e.result != mavlink.MAV_RESULT_TEMPORARILY_REJECTED or attempt == retries:
                    raise
            time.sleep(retry_wait_s)

    def wait_for(self, predicate: Callable[[VehicleState], bool], timeout_s: float,
                 what: str) -> VehicleState:
        """Poll the state until ``predicate`` holds; :class:`CommandError` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s = self.state
            if predicate(s):
                return s
            time.sleep(0.01)
        raise CommandError(f"timed out after {timeout_s:.1f} s waiting for {what} on {self.config.uri}")

    # ------------------------------------------------------------------ I/O thread
    def _run(self) -> None:
        period = 1.0 / self.config.loop_hz
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                self._receive(now)
                state = self.state
                for hook in self._tick_hooks:
                    hook(now, state)
                self._send(now)
            except OSError:
                pass  # a transient socket error: the safety hooks see the stale telemetry
            self._stop.wait(max(0.0, period - (time.monotonic() - now)))

    def _receive(self, now: float) -> None:
        msgs = read_messages(self._conn)
        if not msgs:
            return
        with self._lock:
            s = self._state
            updates: dict = {}
            for m in msgs:
                kind = m.get_type()
                if kind == "BAD_DATA":
                    self.signing_rejects += "signature" in str(getattr(m, "reason", "")).lower()
                    continue
                src = m.get_srcSystem()
                if kind == "HEARTBEAT":
                    if m.type in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
                        continue
                    try:
                        flavour = modes.flavour_of_autopilot(m.autopilot)
                    except ValueError:
                        continue
                    if self.target_system == 0:
                        self.target_system, self.target_component = src, m.get_srcComponent()
                    if src != self.target_system:
                        continue
                    updates.update(flavour=flavour, t_heartbeat=now,
                                   mode=modes.decode_mode(flavour, m.custom_mode),
                                   armed=bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))
                elif self.target_system and src != self.target_system:
                    continue
                elif kind == "LOCAL_POSITION_NED":
                    pos = np.array([m.x, m.y, m.z])
                    prev = updates.get("position", s.position)
                    if np.isfinite(prev).all() and np.linalg.norm(pos - prev) > 5.0:
                        updates["position_jumps"] = updates.get("position_jumps", s.position_jumps) + 1
                    updates.update(position=pos, velocity=np.array([m.vx, m.vy, m.vz]), t_position=now)
                elif kind == "ATTITUDE":
                    updates.update(yaw=float(m.yaw), t_attitude=now)
                elif kind == "GLOBAL_POSITION_INT":
                    updates.update(altitude_amsl=m.alt / 1000.0, relative_altitude=m.relative_alt / 1000.0)
                elif kind == "HOME_POSITION":
                    updates["home_amsl"] = m.altitude / 1000.0
                elif kind == "EXTENDED_SYS_STATE":
                    updates["landed_state"] = int(m.landed_state)
                elif kind == "SYS_STATUS":
                    pct = m.battery_remaining
                    updates["battery_pct"] = float(pct) if pct >= 0 else math.nan
                elif kind == "STATUSTEXT":
                    self.statustexts.append((now, int(m.severity), str(m.text)))
                elif kind == "COMMAND_ACK":
                    waiter = self._acks.pop(m.command, None)
                    if waiter is not None:
                        waiter[1].append(m.result)
                        waiter[0].set()
                if self.target_system and src == self.target_system:
                    updates["t_any"] = now
            if updates:
                self._state = replace(s, **updates)

    def _send(self, now: float) -> None:
        mav = self._conn.mav
        if now - self._last_hb_sent >= 1.0:
            self._last_hb_sent = now
            mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                               mavlink.MAV_STATE_ACTIVE)
        for _ in range(len(self._outbox)):
            self._outbox.popleft()(mav)
        with self._lock:
            hold, self._hold_request = self._hold_request, False
            ramp = self._ramp
            if hold:
                pose = self._state.pose_ned
                if not np.isfinite(pose).all():
                    pose = ramp.setpoint if ramp.setpoint is not None else pose
                if np.isfinite(pose).all():
                    self._goal = pose.copy()
                    ramp.reset(pose)
                self.last_hold_time = now
            if not self._streaming or ramp.setpoint is None:
                return
            due = hold or now - self._last_sp_sent >= 1.0 / self.config.setpoint_hz
            if not due:
                return
            dt = min(now - self._last_sp_sent, 0.2)
            self._last_sp_sent = now
            sp = ramp.step(self._goal, dt)
        if self.guard is not None:
            guarded = self.guard(sp)
            if guarded is None:
                self.setpoints_blocked += 1
                return
            sp = guarded
        mav.set_position_target_local_ned_send(
            int(now * 1000) & 0xFFFFFFFF, self.target_system, self.target_component,
            mavlink.MAV_FRAME_LOCAL_NED, _POSITION_YAW_MASK, float(sp[0]), float(sp[1]), float(sp[2]),
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(sp[3]), 0.0)
        self.setpoints_sent += 1
        self.stream_started_at = min(self.stream_started_at, now)
