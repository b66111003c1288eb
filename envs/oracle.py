"""The analytic expert: follows an episode's dense reference path from wherever the agent is.

Every task class builds its own reference (straight line, arc for Surround, detour for Pass, glide for
Land ...); the oracle only has to track it. From the current pose it takes, waypoint by waypoint, the
furthest reference pose still reachable in one waypoint (every body-frame axis within ``step_m`` and
yaw within ``step_yaw``) and moves there exactly. Off the path (DAgger-style queries from an agent's
pose) it heads for a point just ahead of the nearest reference pose with clipped steps, which brings it
back. Once at the final pose it outputs zeros, and a segment of zeros is the stop.
"""

from __future__ import annotations

import numpy as np

from sb3_worldvln.envs.geometry import apply_waypoints, body_delta

# Tolerances of the reachability test, so that float round-off never turns an exact move infeasible.
_EPS_M = 1e-6
_EPS_RAD = 1e-7
# Metres per radian when comparing poses that differ in yaw (rotations in place have equal positions).
_YAW_WEIGHT_M_PER_RAD = 1.0
# When off the path, aim this many reference points (about 0.5 m) past the nearest one.
_OFF_PATH_LOOKAHEAD = 10
# Points reachable in one waypoint lie within ~0.9 m / 15 degrees, i.e. fewer than 20 reference points
# (5 cm / 1 degree apart) ahead; searching a window instead of the whole path keeps the oracle cheap.
_REACH_WINDOW = 64
# Closer than this to the final pose counts as arrived.
_ARRIVED_M = 1e-4
_ARRIVED_RAD = 1e-4


class Oracle:
    """Expert for one episode.

    :param reference: (M, 4) dense reference poses (world frame), ending at the goal.
    :param segment_len: K, waypoints per segment.
    :param step_m: metres per unit of normalised translation action.
    :param step_yaw: radians per unit of normalised yaw action.
    """

    def __init__(self, reference: np.ndarray, segment_len: int, step_m: float, step_yaw: float) -> None:
        self.reference = np.asarray(reference, dtype=np.float64)
        self.segment_len = segment_len
        self.limits = np.array([step_m, step_m, step_m, step_yaw])
        self.progress = 0  # index into the reference reached so far (never decreases)

    def observe(self, pose: np.ndarray) -> None:
        """Advance the progress index to the reference pose nearest to the agent's actual ``pose``."""
        self.progress = max(self.progress, self._nearest(pose, self.progress))

    def segment(self, pose: np.ndarray) -> np.ndarray:
        """Expert segment from ``pose``: (K, 4) float32 actions in normalised units, in [-1, 1]."""
        self.observe(pose)
        progress = self.progress
        deltas = np.zeros((self.segment_len, 4))
        current = np.asarray(pose, dtype=np.float64).copy()
        goal = self.reference[-1]
        for k in range(self.segment_len):
            to_goal = body_delta(current, goal[None])[0]
            if np.all(np.abs(to_goal[:3]) < _ARRIVED_M) and abs(to_goal[3]) < _ARRIVED_RAD:
                break
            ahead = body_delta(current, self.reference[progress : progress + _REACH_WINDOW])
            reachable = np.all(np.abs(ahead) <= self.limits + np.array([_EPS_M] * 3 + [_EPS_RAD]), axis=1)
            if reachable.any():
                step = int(np.flatnonzero(reachable)[-1])
                deltas[k] = ahead[step]
                progress += step
            else:
                nearest = self._nearest(current, progress)
                target = min(nearest + _OFF_PATH_LOOKAHEAD, len(self.reference) - 1)
                deltas[k] = np.clip(body_delta(current, self.reference[target][None])[0], -self.limits,
                                    self.limits)
                progress = nearest
            current = apply_waypoints(current, deltas[k : k + 1])[0]
        return np.clip(deltas / self.limits, -1.0, 1.0).astype(np.float32)

    def rollout(self, start: np.ndarray, max_segments: int) -> np.ndarray:
        """The expert's own trajectory from ``start``: (1 + K * n, 4) poses after every waypoint, up to
        and including its stop segment. This, not the dense reference, is the ground-truth path the
        nDTW metrics compare against: both then have one pose per waypoint, as in the benchmarks."""
        pose = np.asarray(start, dtype=np.float64)
        poses = [pose[None]]
        for _ in range(max_segments):
            actions = self.segment(pose)
            executed = apply_waypoints(pose, actions * self.limits)
            poses.append(executed)
            pose = executed[-1]
            if not actions.any():
                break
        self.progress = 0
        return np.concatenate(poses)

    def _nearest(self, pose: np.ndarray, start: int) -> int:
        rest = self.reference[start:]
        d = body_delta(pose, rest)
        cost = np.linalg.norm(d[:, :3], axis=1) + _YAW_WEIGHT_M_PER_RAD * np.abs(d[:, 3])
        return start + int(np.argmin(cost))
