"""Frames: body-frame waypoint segments -> absolute ``MAV_FRAME_LOCAL_NED`` targets, and back.

Our world frame (``interfaces.md``) is x east/forward, y north/left, z up, yaw counter-clockwise from
+x (ENU). MAVLink's LOCAL_NED is x north, y east, z down, yaw clockwise from north. So

* ``north = y``, ``east = x``, ``down = -z``
* ``yaw_ned = pi/2 - yaw``, wrapped to (-pi, pi]

(ENU yaw 0 faces east = NED yaw +pi/2; ENU yaw +pi/2 faces north = NED yaw 0). A waypoint
``(dx, dy, dz, dyaw)`` of a segment moves ``dx`` forward and ``dy`` left at the current heading, ``dz``
up, then turns ``dyaw`` counter-clockwise; waypoints chain from the previous *commanded* goal, not the
measured pose, so tracking errors do not accumulate into the plan.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap radians to (-pi, pi]."""
    w = np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), 2 * np.pi)
    return float(w) if np.ndim(w) == 0 else w


def enu_to_ned(poses: np.ndarray) -> np.ndarray:
    """``(..., 4)`` world poses (x, y, z, yaw) -> ``(..., 4)`` LOCAL_NED (north, east, down, yaw_ned)."""
    p = np.asarray(poses, dtype=np.float64)
    return np.stack([p[..., 1], p[..., 0], -p[..., 2], wrap_angle(np.pi / 2 - p[..., 3])], axis=-1)


def ned_to_enu(ned: np.ndarray) -> np.ndarray:
    """Inverse of :func:`enu_to_ned`."""
    q = np.asarray(ned, dtype=np.float64)
    return np.stack([q[..., 1], q[..., 0], -q[..., 2], wrap_angle(np.pi / 2 - q[..., 3])], axis=-1)


def chain_waypoints(start: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """Absolute world poses of a segment.

    :param start: ``(4,)`` world pose (x, y, z, yaw) the segment starts from (metres, radians).
    :param deltas: ``(K, 4)`` body-frame steps (dx forward, dy left, dz up, dyaw ccw), metres / radians.
    :return: ``(K, 4)`` world poses after each waypoint, yaw wrapped to (-pi, pi].
    """
    x, y, z, yaw = (float(v) for v in start)
    out = np.empty((len(deltas), 4), dtype=np.float64)
    for k, (dx, dy, dz, dyaw) in enumerate(np.asarray(deltas, dtype=np.float64)):
        c, s = np.cos(yaw), np.sin(yaw)
        x += c * dx - s * dy
        y += s * dx + c * dy
        z += dz
        yaw = wrap_angle(yaw + dyaw)
        out[k] = (x, y, z, yaw)
    return out


def scale_actions(actions: np.ndarray, step_m: float, step_yaw_deg: float) -> np.ndarray:
    """``(K, 4)`` normalised actions in [-1, 1] -> body-frame steps in metres and radians."""
    a = np.asarray(actions, dtype=np.float64)
    return a * np.array([step_m, step_m, step_m, np.deg2rad(step_yaw_deg)])


def relative_state(pose: np.ndarray, start: np.ndarray, segment_fraction: float) -> np.ndarray:
    """The ``state`` observation: ``(6,) float32`` = position relative to ``start`` in the start
    heading's frame (metres), sin and cos of the yaw relative to start, and segment index / max."""
    d = np.asarray(pose[:3], dtype=np.float64) - np.asarray(start[:3], dtype=np.float64)
    c, s = np.cos(start[3]), np.sin(start[3])
    dyaw = wrap_angle(pose[3] - start[3])
    return np.array(
        [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2], np.sin(dyaw), np.cos(dyaw), segment_fraction],
        dtype=np.float32,
    )
