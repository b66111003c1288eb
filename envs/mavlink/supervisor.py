"""The safety supervisor: watches one vehicle from inside its link's I/O thread and reacts.

Every I/O loop (100 Hz by default) it checks the conditions below and, when one holds, responds at
once, escalating while it persists (``escalate_after_s``):

=====================  ==========================================  ========================
condition              detected when                               first response
=====================  ==========================================  ========================
link lost              no packet for ``telemetry_timeout_s``       1 hold position
stale / invalid state  position older than ``max_position_age_s``,  1 hold position
                       non-finite, or a jump > 5 m
outside the fence      measured position outside the geofence      2 autopilot Hold
emergency stop         :meth:`emergency_stop`, the signal, or       2 autopilot Hold
                       ``stop_file`` exists
battery floor          battery below ``battery_floor_pct``         3 Land / RTL
mode taken over        the mode changes to one we did not ask for  stop commanding, forever
=====================  ==========================================  ========================

Levels: 1 = freeze the streamed setpoint at the current position (works while OFFBOARD lasts),
2 = also command the autopilot's own Hold/Loiter, 3 = Land (or RTL). Commands never block here (the
loop must keep running); mode requests are repeated each second until HEARTBEAT confirms them. A mode
change we did not request (a pilot's switch, the autopilot's own failsafe) latches ``override``: the
supervisor stops the setpoint stream and nobody re-enters OFFBOARD/GUIDED through this supervisor.
"""

from __future__ import annotations

import collections
import math
import os
import signal
import threading
import time
from collections.abc import Callable
from enum import IntEnum

import numpy as np

from sb3_worldvln.envs.mavlink.link import MAVLinkLink, VehicleState
from sb3_worldvln.envs.mavlink.safety import SafetyConfig, TargetGuard


class Level(IntEnum):
    NONE = 0
    HOLD_POSITION = 1
    AUTOPILOT_HOLD = 2
    FINAL = 3


class SafetySupervisor:
    """Attach to ``link`` (installs the setpoint guard and a tick hook).

    :param link: the vehicle's link.
    :param config: limits and opt-outs.
    :param on_event: called with a dict for every safety event, from the I/O thread (keep it fast).
    """

    def __init__(self, link: MAVLinkLink, config: SafetyConfig,
                 on_event: Callable[[dict], None] | None = None) -> None:
        self.link = link
        self.config = config
        self.on_event = on_event
        self.guard = TargetGuard(config)
        link.guard = self.guard
        self.level = Level.NONE
        self.reasons: set[str] = set()
        self.override = False
        self.events: collections.deque = collections.deque(maxlen=1000)
        self.last_response_time = -math.inf
        self._estop = threading.Event()
        self.estop_reason = ""
        self._controlling = False
        self._requested: set[str] = set()
        self._level_since = -math.inf
        self._wanted_mode: str | None = None
        self._last_mode_request = -math.inf
        self._jumps_seen = 0
        link.add_tick_hook(self._tick)

    # ------------------------------------------------------------------ operator API (any thread)
    def emergency_stop(self, reason: str = "operator") -> None:
        """Stop now: hold position and command the autopilot's Hold (acts within one I/O loop)."""
        self.estop_reason = reason
        self._estop.set()
        self.link.goal_locked = True
        self.link.hold()

    def install_signal_handler(self, signum: int = signal.SIGUSR1) -> None:
        """Make ``kill -USR1 <pid>`` an emergency stop (call from the main thread)."""
        signal.signal(signum, lambda *_: self.emergency_stop(f"signal {signum}"))

    def engage(self, mode: str) -> None:
        """Called once the env itself has put the vehicle in ``mode`` (OFFBOARD): from now on a mode
        change nobody here requested is a take-over."""
        if self.override:
            raise RuntimeError("the mode was taken over earlier; this supervisor will not re-engage")
        self._requested = {mode}
        self._controlling = True

    def expect_mode(self, mode: str) -> None:
        """Declare a mode the env is about to request itself (so it is not read as a take-over)."""
        self._requested.add(mode)

    @property
    def active(self) -> bool:
        """Whether the env must stop flying (a response is in force or the mode was taken over)."""
        return self.level > Level.NONE or self.override

    def clear(self) -> bool:
        """Reset to NONE if nothing is wrong any more; False (and nothing changes) otherwise. An
        emergency stop, a battery response and a take-over never clear."""
        if self.override or self._estop.is_set() or self.level >= Level.FINAL:
            return False
        if self._conditions(time.monotonic(), self.link.state):
            return False
        self.level, self.reasons = Level.NONE, set()
        self.link.goal_locked = False
        return True

    # ------------------------------------------------------------------ I/O thread
    def _conditions(self, now: float, s: VehicleState) -> dict[str, Level]:
        c = self.config
        out: dict[str, Level] = {}
        if c.monitor_link and now - s.t_any > c.telemetry_timeout_s:
            out["link_lost"] = Level.HOLD_POSITION
        elif now - s.t_position > c.max_position_age_s:
            out["stale_position"] = Level.HOLD_POSITION
        if not (np.isfinite(s.position).all() and math.isfinite(s.yaw)):
            out["invalid_state"] = Level.HOLD_POSITION
        if s.position_jumps > self._jumps_seen:
            out["position_jump"] = Level.HOLD_POSITION
        if self._estop.is_set() or (c.stop_file is not None and os.path.exists(c.stop_file)):
            out["emergency_stop"] = Level.AUTOPILOT_HOLD
        if self._controlling and c.enforce_geofence and np.isfinite(s.position).all() \
                and not c.geofence.contains(s.position):
            out["outside_fence"] = Level.AUTOPILOT_HOLD
        if c.monitor_battery and s.battery_pct < c.battery_floor_pct:  # NaN (unknown) compares False
            out["battery_low"] = Level.FINAL
        return out

    def _tick(self, now: float, s: VehicleState) -> None:
        if self.override:
            return
        if self._controlling and s.mode not in self._requested and s.mode != "UNKNOWN":
            self.override = True
            self.link.goal_locked = True
            self.link.stop_streaming()
            self._event(now, "mode_override", mode=s.mode)
            return
        if not self._controlling:
            return
        found = self._conditions(now, s)
        self._jumps_seen = s.position_jumps
        if found:
            self.reasons |= set(found)
            wanted = max(found.values())
            if wanted > self.level:
                self._respond(now, wanted, sorted(found))
            elif now - self._level_since > self.config.escalate_after_s and self.level < Level.FINAL:
                self._respond(now, Level(self.level + 1), sorted(found))
        if self._wanted_mode is not None and s.mode != self._wanted_mode \
                and now - self._last_mode_request > 1.0:
            self.link.request_mode_nowait(self._wanted_mode)
            self._last_mode_request = now

    def _respond(self, now: float, level: Level, reasons: list[str]) -> None:
        self.level, self._level_since = level, now
        self.link.goal_locked = True
        self.link.hold()
        if level >= Level.AUTOPILOT_HOLD:
            mode = "HOLD" if level == Level.AUTOPILOT_HOLD else self.config.final_action.upper()
            self._requested.add(mode)
            self._wanted_mode = mode
            self.link.request_mode_nowait(mode)
            self._last_mode_request = now
        self.last_response_time = now
        self._event(now, "safety_response", level=level.name, reasons=reasons)

    def _event(self, now: float, kind: str, **data) -> None:
        ev = {"t": now, "wall_time": time.time(), "event": kind, **data}
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)
