"""Poses, frames and dense reference paths.

A pose is ``(x, y, z, yaw)``: metres in the world frame (x forward, y left, z up) and yaw in radians,
counter-clockwise from +x. Reference paths are dense ``(M, 4)`` pose arrays (about 5 cm / 1 degree
apart) that the oracle follows and the nDTW metrics compare against. Path yaw is unwrapped (continuous),
so a 180-degree rotation to the left is distinguishable from one to the right.
"""

from __future__ import annotations

import numpy as np

PATH_SPACING_M = 0.05
PATH_SPACING_RAD = np.deg2rad(1.0)


def wrap_angle(angle):
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def yaw_towards(src, dst) -> float:
    """Yaw (radians) of the horizontal direction from ``src`` to ``dst`` (each at least (x, y))."""
    return float(np.arctan2(dst[1] - src[1], dst[0] - src[0]))


def rotate_xy(vec, yaw):
    """Rotate the x, y components of ``(..., >=2)`` vectors by ``yaw`` radians (CCW)."""
    vec = np.asarray(vec, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    out = vec.copy()
    out[..., 0] = c * vec[..., 0] - s * vec[..., 1]
    out[..., 1] = s * vec[..., 0] + c * vec[..., 1]
    return out


def to_local(poses, origin) -> np.ndarray:
    """Express world poses ``(..., 4)`` in the frame of ``origin`` (4,): origin at zero, heading +x."""
    poses = np.asarray(poses, dtype=np.float64)
    out = poses.copy()
    out[..., :3] = poses[..., :3] - origin[:3]
    out[..., :2] = rotate_xy(out[..., :2], -origin[3])
    out[..., 3] = poses[..., 3] - origin[3]
    return out


def from_local(poses, origin) -> np.ndarray:
    """Inverse of :func:`to_local`."""
    poses = np.asarray(poses, dtype=np.float64)
    out = poses.copy()
    out[..., :2] = rotate_xy(poses[..., :2], origin[3])
    out[..., :3] = out[..., :3] + origin[:3]
    out[..., 3] = poses[..., 3] + origin[3]
    return out


def apply_waypoints(pose, deltas) -> np.ndarray:
    """Execute body-frame waypoints from ``pose``.

    :param pose: (4,) start pose.
    :param deltas: (K, 4) metric waypoints (dx, dy, dz in metres in the body frame at the current
        heading, then dyaw in radians).
    :return: (K, 4) pose after each waypoint (yaw unwrapped).
    """
    pose, deltas = np.asarray(pose, dtype=np.float64), np.asarray(deltas, dtype=np.float64)
    return apply_waypoints_batch(pose[None], deltas[None])[0]


def apply_waypoints_batch(poses: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """:func:`apply_waypoints` for N poses at once: (N, 4) and (N, K, 4) metric waypoints -> (N, K, 4)."""
    out = np.empty(deltas.shape, dtype=np.float64)
    current = np.asarray(poses, dtype=np.float64).copy()
    for k in range(deltas.shape[1]):
        c, s = np.cos(current[:, 3]), np.sin(current[:, 3])
        d = deltas[:, k]
        current[:, 0] += c * d[:, 0] - s * d[:, 1]
        current[:, 1] += s * d[:, 0] + c * d[:, 1]
        current[:, 2] += d[:, 2]
        current[:, 3] += d[:, 3]
        out[:, k] = current
    return out


def body_delta(poses, targets) -> np.ndarray:
    """Body-frame waypoint deltas (dx, dy, dz, dyaw) from ``poses`` (..., 4) to ``targets`` (..., 4),
    broadcast against each other; dyaw is the wrapped difference, so it is the short way round."""
    poses = np.asarray(poses, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    d = targets - poses
    c, s = np.cos(poses[..., 3]), np.sin(poses[..., 3])
    out = np.empty(np.broadcast_shapes(poses.shape, targets.shape))
    out[..., 0] = c * d[..., 0] + s * d[..., 1]
    out[..., 1] = -s * d[..., 0] + c * d[..., 1]
    out[..., 2] = d[..., 2]
    out[..., 3] = wrap_angle(d[..., 3])
    return out


# ---------------------------------------------------------------------------------------- paths


def line_path(start, end, yaw_start: float | None = None, yaw_delta: float = 0.0) -> np.ndarray:
    """Straight segment from ``start`` to ``end`` positions (3,), yaw going from ``yaw_start`` by
    ``yaw_delta`` radians (signed: the sweep direction is kept) linearly along the way."""
    start = np.asarray(start, dtype=np.float64)[:3]
    end = np.asarray(end, dtype=np.float64)[:3]
    yaw_start = 0.0 if yaw_start is None else float(yaw_start)
    n = _num_points(np.linalg.norm(end - start), abs(yaw_delta))
    t = np.linspace(0.0, 1.0, n)[:, None]
    xyz = start + t * (end - start)
    yaw = yaw_start + t[:, 0] * yaw_delta
    return np.column_stack([xyz, yaw])


def rotation_path(pose, yaw_delta: float) -> np.ndarray:
    """Rotate in place by ``yaw_delta`` radians (positive = left / counter-clockwise)."""
    return line_path(pose[:3], pose[:3], pose[3], yaw_delta)


def arc_path(centre, radius: float, theta_start: float, theta_delta: float, z_start: float,
             z_end: float, face_centre: bool = True, yaw_start: float | None = None) -> np.ndarray:
    """Horizontal arc around ``centre`` (x, y) from polar angle ``theta_start`` sweeping ``theta_delta``
    radians (positive = counter-clockwise), altitude going linearly from ``z_start`` to ``z_end``.

    With ``face_centre`` the yaw looks at the centre throughout; otherwise it stays ``yaw_start``.
    """
    turn = abs(theta_delta) if face_centre else 0.0
    n = _num_points(abs(theta_delta) * radius + abs(z_end - z_start), turn)
    t = np.linspace(0.0, 1.0, n)
    theta = theta_start + t * theta_delta
    x = centre[0] + radius * np.cos(theta)
    y = centre[1] + radius * np.sin(theta)
    z = z_start + t * (z_end - z_start)
    yaw = theta + np.pi if face_centre else np.full(n, float(yaw_start))
    return np.column_stack([x, y, z, yaw])


def concat_paths(*paths: np.ndarray) -> np.ndarray:
    """Join paths end to start, unwrapping each one's yaw onto the previous one's end."""
    out = [np.asarray(paths[0], dtype=np.float64)]
    for p in paths[1:]:
        p = np.asarray(p, dtype=np.float64).copy()
        prev_yaw = out[-1][-1, 3]
        p[:, 3] += prev_yaw + wrap_angle(p[0, 3] - prev_yaw) - p[0, 3]
        out.append(p[1:] if len(p) > 1 else p[:0])
    return np.concatenate(out, axis=0)


def path_length(path: np.ndarray) -> float:
    """Length of the position part of a path, metres."""
    return float(np.linalg.norm(np.diff(path[:, :3], axis=0), axis=1).sum())


def _num_points(distance: float, angle: float) -> int:
    return int(max(2, np.ceil(max(distance / PATH_SPACING_M, angle / PATH_SPACING_RAD)) + 1))
