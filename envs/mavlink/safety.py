"""The safety layer's pure parts: configuration, per-action clamps and the geofence / altitude guard.

Everything here is on by default; each opt-out is an explicit flag in :class:`SafetyConfig`. The
stateful part (watching telemetry, the emergency stop, escalation) is :mod:`.supervisor`.

Geofence and altitude are in LOCAL_NED around the EKF origin (north, east metres; altitude = -down).
Both fence shapes are convex, so a straight path between two points inside stays inside: checking
every streamed setpoint (the link calls :meth:`TargetGuard.__call__` on each) bounds the commanded
path, and the vehicle's braking kinematics bound its overshoot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

FENCE_KINDS = ("cylinder", "box")
FINAL_ACTIONS = ("land", "rtl")


@dataclass
class Geofence:
    """A cylinder (``center_ne``, ``radius_m``) or box (``north_range``, ``east_range``) in LOCAL_NED,
    with an altitude band ``[min_altitude_m, max_altitude_m]`` (metres above the origin) and an inner
    ``margin_m`` targets are kept inside."""

    kind: str = "cylinder"
    center_ne: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 10.0
    north_range: tuple[float, float] = (-10.0, 10.0)
    east_range: tuple[float, float] = (-10.0, 10.0)
    min_altitude_m: float = 1.0
    max_altitude_m: float = 10.0
    margin_m: float = 0.5

    def __post_init__(self) -> None:
        if self.kind not in FENCE_KINDS:
            raise ValueError(f"kind={self.kind!r} is not valid; choose one of {FENCE_KINDS}")
        if not 1.0 <= self.radius_m <= 10_000:
            raise ValueError(f"radius_m={self.radius_m} is out of range; valid: 1 to 10000")
        for name in ("north_range", "east_range"):
            lo, hi = getattr(self, name)
            if not hi - lo >= 2.0:
                raise ValueError(f"{name}={getattr(self, name)} must span at least 2 m (low < high)")
        if not 0.0 <= self.min_altitude_m < self.max_altitude_m <= 500:
            raise ValueError(f"altitude band [{self.min_altitude_m}, {self.max_altitude_m}] is not valid; "
                             "need 0 <= min_altitude_m < max_altitude_m <= 500")
        if not 0.0 <= self.margin_m < min(self.radius_m, self.max_altitude_m - self.min_altitude_m) / 2:
            raise ValueError(f"margin_m={self.margin_m} must be >= 0 and under half the fence size")

    def contains(self, ned: np.ndarray, margin: float = 0.0) -> bool:
        """Whether the point (north, east, down) is inside the fence shrunk by ``margin`` metres."""
        n, e, d = (float(v) for v in ned[:3])
        alt = -d
        if not (self.min_altitude_m + margin <= alt <= self.max_altitude_m - margin):
            return False
        if self.kind == "cylinder":
            return math.hypot(n - self.center_ne[0], e - self.center_ne[1]) <= self.radius_m - margin
        return (self.north_range[0] + margin <= n <= self.north_range[1] - margin
                and self.east_range[0] + margin <= e <= self.east_range[1] - margin)

    def margin(self, ned: np.ndarray) -> float:
        """Signed distance from the point (north, east, down) to the fence's boundary, metres: positive
        inside, negative outside (the breach depth)."""
        n, e, d = (float(v) for v in ned[:3])
        alt = -d
        vertical = min(alt - self.min_altitude_m, self.max_altitude_m - alt)
        if self.kind == "cylinder":
            horizontal = self.radius_m - math.hypot(n - self.center_ne[0], e - self.center_ne[1])
        else:
            horizontal = min(n - self.north_range[0], self.north_range[1] - n,
                             e - self.east_range[0], self.east_range[1] - e)
        return min(vertical, horizontal)

    def clip(self, ned: np.ndarray) -> np.ndarray:
        """The nearest point to (north, east, down) inside the fence shrunk by ``margin_m``."""
        out = np.array(ned[:3], dtype=np.float64)
        m = self.margin_m
        out[2] = -np.clip(-out[2], self.min_altitude_m + m, self.max_altitude_m - m)
        if self.kind == "cylinder":
            c = np.asarray(self.center_ne, dtype=np.float64)
            r = np.linalg.norm(out[:2] - c)
            if r > self.radius_m - m:
                out[:2] = c + (out[:2] - c) * (self.radius_m - m) / r
        else:
            out[0] = np.clip(out[0], self.north_range[0] + m, self.north_range[1] - m)
            out[1] = np.clip(out[1], self.east_range[0] + m, self.east_range[1] - m)
        return out


@dataclass
class SafetyConfig:
    """Every safety limit (SI units; angles in degrees). Defaults suit a first outdoor flight.

    Clamps (applied to each segment before it becomes targets):

    :param max_waypoint_horizontal_m, max_waypoint_vertical_m, max_waypoint_yaw_deg: per waypoint.
    :param max_segment_horizontal_m, max_segment_vertical_m, max_segment_yaw_deg: summed over a segment.

    Flight envelope:

    :param geofence: a :class:`Geofence` (checked on every setpoint before it is sent).
    :param max_speed_m_s: setpoint speed, m/s; ``max_accel_m_s2`` its ramp; ``max_yaw_rate_deg_s`` its
        turn rate.

    Monitoring (by the supervisor, every I/O loop):

    :param telemetry_timeout_s: no telemetry for this long = link lost (hold within it + one loop).
    :param max_position_age_s: older LOCAL_POSITION_NED = stale state.
    :param battery_floor_pct: below it, ``final_action``.
    :param escalate_after_s: an unresolved response escalates after this long (hold -> autopilot
        Hold -> ``final_action``).
    :param final_action: ``"land"`` or ``"rtl"``.
    :param stop_file: if this file exists, emergency stop (an operator's key/file trigger); or None.

    Explicit opt-outs (each defaults to the safe choice):

    :param allow_arming: the env may arm the vehicle and take off (default False: arm it yourself).
    :param enforce_geofence: clip targets into the geofence (False: no fence; do not).
    :param monitor_battery: apply ``battery_floor_pct``.
    :param monitor_link: treat telemetry silence as link loss.
    """

    max_waypoint_horizontal_m: float = 0.5
    max_waypoint_vertical_m: float = 0.5
    max_waypoint_yaw_deg: float = 15.0
    max_segment_horizontal_m: float = 3.0
    max_segment_vertical_m: float = 2.0
    max_segment_yaw_deg: float = 90.0
    geofence: Geofence = field(default_factory=Geofence)
    max_speed_m_s: float = 1.0
    max_accel_m_s2: float = 1.0
    max_yaw_rate_deg_s: float = 45.0
    telemetry_timeout_s: float = 0.3
    max_position_age_s: float = 0.3
    battery_floor_pct: float = 30.0
    escalate_after_s: float = 3.0
    final_action: str = "land"
    stop_file: str | None = None
    allow_arming: bool = False
    enforce_geofence: bool = True
    monitor_battery: bool = True
    monitor_link: bool = True

    def __post_init__(self) -> None:
        limits = {
            "max_waypoint_horizontal_m": (0.01, 5.0), "max_waypoint_vertical_m": (0.01, 5.0),
            "max_waypoint_yaw_deg": (0.1, 90.0), "max_segment_horizontal_m": (0.01, 50.0),
            "max_segment_vertical_m": (0.01, 20.0), "max_segment_yaw_deg": (0.1, 360.0),
            "max_speed_m_s": (0.05, 15.0), "max_accel_m_s2": (0.1, 10.0), "max_yaw_rate_deg_s": (1.0, 360.0),
            "telemetry_timeout_s": (0.05, 5.0), "max_position_age_s": (0.05, 5.0),
            "battery_floor_pct": (0.0, 90.0), "escalate_after_s": (0.1, 60.0),
        }
        for name, (lo, hi) in limits.items():
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and lo <= v <= hi):
                raise ValueError(f"{name}={v!r} is out of range; valid: {lo} to {hi}")
        if self.final_action not in FINAL_ACTIONS:
            raise ValueError(f"final_action={self.final_action!r} is not valid; "
                             f"choose one of {FINAL_ACTIONS}")
        if isinstance(self.geofence, dict):
            self.geofence = Geofence(**self.geofence)


def clamp_segment(deltas: np.ndarray, config: SafetyConfig) -> tuple[np.ndarray, list[str]]:
    """Clamp a segment of body-frame steps to the per-waypoint and per-segment limits.

    :param deltas: ``(K, 4)`` steps (dx, dy, dz metres, dyaw radians). Non-finite entries make the
        whole segment a hover (zeros): a policy emitting NaN has no trustworthy part.
    :return: the clamped ``(K, 4)`` float64 steps and the names of the clamps that acted.
    :raises ValueError: ``deltas`` is not ``(K, 4)``.
    """
    d = np.array(deltas, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 4 or d.shape[0] < 1:
        raise ValueError(f"a segment must be (K, 4) body-frame steps, got shape {d.shape}")
    events: list[str] = []
    if not np.isfinite(d).all():
        return np.zeros_like(d), ["non_finite_action"]
    c = config
    h = np.hypot(d[:, 0], d[:, 1])
    over = h > c.max_waypoint_horizontal_m
    if over.any():
        d[over, :2] *= (c.max_waypoint_horizontal_m / h[over])[:, None]
        events.append("waypoint_horizontal")
    yaw_max = math.radians(c.max_waypoint_yaw_deg)
    if (np.abs(d[:, 2]) > c.max_waypoint_vertical_m).any() or (np.abs(d[:, 3]) > yaw_max).any():
        events.append("waypoint_vertical_or_yaw")
    d[:, 2] = np.clip(d[:, 2], -c.max_waypoint_vertical_m, c.max_waypoint_vertical_m)
    d[:, 3] = np.clip(d[:, 3], -yaw_max, yaw_max)
    for cols, limit, name in (((0, 1), c.max_segment_horizontal_m, "segment_horizontal"),
                              ((2,), c.max_segment_vertical_m, "segment_vertical"),
                              ((3,), math.radians(c.max_segment_yaw_deg), "segment_yaw")):
        total = float(np.sum(np.linalg.norm(d[:, cols], axis=1)))
        if total > limit:
            d[:, cols] *= limit / total
            events.append(name)
    return d, events


class TargetGuard:
    """Checks every setpoint before it is sent: finite, inside the geofence and altitude band.

    Called as ``guard(setpoint)`` with ``(4,)`` north, east, down, yaw_ned; returns the setpoint,
    clipped into the fence (shrunk by its margin) when it was outside, or None when it is not finite
    (the link then sends nothing and the vehicle keeps its last valid setpoint). Counts what it did in
    ``clipped`` and ``blocked``.
    """

    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self.clipped = 0
        self.blocked = 0

    def __call__(self, setpoint: np.ndarray) -> np.ndarray | None:
        sp = np.asarray(setpoint, dtype=np.float64)
        if sp.shape != (4,) or not np.isfinite(sp).all():
            self.blocked += 1
            return None
        if not self.config.enforce_geofence:
            return sp
        fence = self.config.geofence
        if fence.contains(sp, margin=fence.margin_m):
            return sp
        self.clipped += 1
        return np.array([*fence.clip(sp), sp[3]])
