"""Flight modes of the two autopilot flavours: names <-> HEARTBEAT ``custom_mode`` numbers.

PX4 packs its mode into ``custom_mode`` as ``main << 16 | sub << 24`` (``px4_custom_mode.h``); ArduCopter
uses the plain mode number. Both are set with ``MAV_CMD_DO_SET_MODE`` (param1 = base mode with
``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``, param2 = PX4 main mode or ArduPilot mode number, param3 = PX4
sub mode). Mode names used by this package are flavour-neutral where the meaning is shared:

* ``"OFFBOARD"`` - follow the companion's setpoints (PX4 OFFBOARD, ArduPilot GUIDED).
* ``"HOLD"`` - the autopilot holds its position (PX4 AUTO.LOITER, ArduPilot LOITER).
* ``"LAND"``, ``"RTL"``, ``"TAKEOFF"`` - the autopilot's own.
* ``"POSCTL"``, ``"MANUAL"``, ``"ALTCTL"`` - pilot modes (ArduPilot POSHOLD, STABILIZE, ALT_HOLD).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

FLAVOURS = ("px4", "ardupilot")

# PX4 main / sub modes (px4_custom_mode.h)
_PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
_PX4_AUTO_SUB = {"TAKEOFF": 2, "HOLD": 3, "MISSION": 4, "RTL": 5, "LAND": 6}

# ArduCopter mode numbers
_ARDUPILOT = {
    "MANUAL": 0,  # STABILIZE
    "ALTCTL": 2,  # ALT_HOLD
    "OFFBOARD": 4,  # GUIDED
    "HOLD": 5,  # LOITER
    "RTL": 6,
    "LAND": 9,
    "POSCTL": 16,  # POSHOLD
    "BRAKE": 17,
}
# ArduCopter takes off from GUIDED with MAV_CMD_NAV_TAKEOFF; it has no separate takeoff mode.

PILOT_MODES = frozenset({"MANUAL", "ALTCTL", "POSCTL", "ACRO", "STABILIZED"})
"""Modes only a human pilot selects; seeing one means the pilot took over."""

AUTOPILOT_TYPE = {"px4": mavlink.MAV_AUTOPILOT_PX4, "ardupilot": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA}


def flavour_of_autopilot(autopilot: int) -> str:
    """``"px4"`` or ``"ardupilot"`` from HEARTBEAT.autopilot (anything else: ValueError)."""
    for name, value in AUTOPILOT_TYPE.items():
        if value == autopilot:
            return name
    raise ValueError(f"autopilot type {autopilot} is neither PX4 ({mavlink.MAV_AUTOPILOT_PX4}) nor "
                     f"ArduPilot ({mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA})")


def mode_names(flavour: str) -> tuple[str, ...]:
    """Every mode name :func:`encode_mode` accepts for ``flavour``."""
    _check_flavour(flavour)
    if flavour == "px4":
        return tuple(n for n in _PX4_MAIN if n != "AUTO") + tuple(_PX4_AUTO_SUB)
    return tuple(_ARDUPILOT)


def encode_mode(flavour: str, name: str) -> int:
    """HEARTBEAT ``custom_mode`` of mode ``name``."""
    _check_flavour(flavour)
    if flavour == "px4":
        if name in _PX4_AUTO_SUB:
            return (_PX4_MAIN["AUTO"] << 16) | (_PX4_AUTO_SUB[name] << 24)
        if name in _PX4_MAIN and name != "AUTO":
            return _PX4_MAIN[name] << 16
    elif name in _ARDUPILOT:
        return _ARDUPILOT[name]
    raise ValueError(f"mode {name!r} is not a {flavour} mode; valid: {mode_names(flavour)}")


def decode_mode(flavour: str, custom_mode: int) -> str:
    """Mode name of a HEARTBEAT ``custom_mode``; ``"UNKNOWN(<n>)"`` if not one of ours."""
    _check_flavour(flavour)
    if flavour == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        if main == _PX4_MAIN["AUTO"]:
            for name, value in _PX4_AUTO_SUB.items():
                if value == sub:
                    return name
        else:
            for name, value in _PX4_MAIN.items():
                if value == main and name != "AUTO":
                    return name
    else:
        for name, value in _ARDUPILOT.items():
            if value == custom_mode:
                return name
    return f"UNKNOWN({custom_mode})"


def set_mode_params(flavour: str, name: str) -> tuple[float, float, float]:
    """(param1, param2, param3) of ``MAV_CMD_DO_SET_MODE`` selecting ``name``."""
    custom = encode_mode(flavour, name)
    base = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if flavour == "px4":
        return base, float((custom >> 16) & 0xFF), float((custom >> 24) & 0xFF)
    return base, float(custom), 0.0


def decode_set_mode_params(flavour: str, param2: float, param3: float) -> str:
    """Inverse of :func:`set_mode_params` (the vehicle side); NaN params read as 0."""
    p2 = int(param2) if param2 == param2 else 0
    p3 = int(param3) if param3 == param3 else 0
    if flavour == "px4":
        return decode_mode(flavour, (p2 << 16) | (p3 << 24) if p2 == _PX4_MAIN["AUTO"] else p2 << 16)
    return decode_mode(flavour, p2)


def _check_flavour(flavour: str) -> None:
    if flavour not in FLAVOURS:
        raise ValueError(f"flavour={flavour!r} is not valid; choose one of {FLAVOURS}")
