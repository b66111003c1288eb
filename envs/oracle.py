"""The analytic expert: follows each episode's dense reference path from wherever the agent is.

Every task class builds its own reference (straight line, arc for Surround, detour for Pass, glide for
Land ...); the oracle only has to track it. From the current pose it takes, waypoint by waypoint, the
furthest reference pose still reachable in one waypoint (every body-frame axis within ``step_m`` and
yaw within ``step_yaw``) and moves there exactly. Off the path (DAgger-style queries from an agent's
pose) it heads for a point just ahead of the nearest reference pose with clipped steps, which brings it
back. Once at the final pose it outputs zeros, and a segment of zeros is the stop.

:class:`BatchOracle` does this for N episodes at once with array operations (the batched simulator's
hot path); :class:`Oracle` is the same thing for one episode.
"""

from __future__ import annotations

import numpy as np

from sb3_worldvln.envs.geometry import apply_waypoints_batch, body_delta, wrap_angle

# Tolerances of the reachability test, so that float round-off never turns an exact move infeasible.
_EPS = np.array([1e-6, 1e-6, 1e-6, 1e-7])
# Metres per radian when comparing poses that differ in yaw (rotations in place have equal positions).
_YAW_WEIGHT_M_PER_RAD = 1.0
# When off the path, aim this many reference points (about 0.5 m) past the nearest one.
_OFF_PATH_LOOKAHEAD = 10
# Points reachable in one waypoint lie within ~0.9 m / 15 degrees, i.e. fewer than 20 reference points
# (5 cm / 1 degree apart) ahead; searching a window instead of the whole path keeps the oracle cheap.
_REACH_WINDOW = 64
# Closer than this to the final pose counts as arrived.
_ARRIVED = np.array([1e-4, 1e-4, 1e-4, 1e-4])


class BatchOracle:
    """Experts for N episodes.

    :param num_slots: N.
    :param segment_len: K, waypoints per segment.
    :param step_m: metres per unit of normalised translation action.
    :param step_yaw: radians per unit of normalised yaw action.
    """

    def __init__(self, num_slots: int, segment_len: int, step_m: float, step_yaw: float) -> None:
        self.segment_len = segment_len
        self.limits = np.array([step_m, step_m, step_m, step_yaw])
        self._references: list[np.ndarray | None] = [None] * num_slots
        self.progress = np.zeros(num_slots, np.int64)  # reference index reached (never decreases)
        self._padded: np.ndarray | None = None  # (N, M_max, 4), each row padded with its goal
        self._lengths = np.ones(num_slots, np.int64)

    def set_reference(self, slot: int, reference: np.ndarray) -> None:
        """Start slot ``slot`` on a new (M, 4) world-frame reference ending at its goal."""
        self._references[slot] = np.asarray(reference, dtype=np.float64)
        self.progress[slot] = 0
        self._padded = None

    def segment(self, poses: np.ndarray, slots=None) -> np.ndarray:
        """Expert segments from ``poses`` (n, 4) of ``slots`` (default: all): (n, K, 4) float32 actions
        in normalised units, in [-1, 1]. Advances each slot's progress to its nearest reference pose."""
        slots = np.arange(len(self._references)) if slots is None else np.asarray(slots, np.int64)
        refs, lengths = self._arrays()
        refs, lengths = refs[slots], lengths[slots]
        current = np.asarray(poses, dtype=np.float64).copy()
        self.progress[slots] = np.maximum(self.progress[slots], _nearest(refs, lengths, current, self.progress[slots]))
        progress = self.progress[slots].copy()
        rows = np.arange(len(slots))
        goal = refs[rows, lengths - 1]
        window = np.arange(_REACH_WINDOW)
        deltas = np.zeros((len(slots), self.segment_len, 4))
        for k in range(self.segment_len):
            arrived = np.all(np.abs(body_delta(current, goal)) < _ARRIVED, axis=1)
            idx = np.minimum(progress[:, None] + window, lengths[:, None] - 1)  # (n, W)
            ahead = body_delta(current[:, None], refs[rows[:, None], idx])  # (n, W, 4)
            reachable = np.all(np.abs(ahead) <= self.limits + _EPS, axis=2)
            can_reach = reachable.any(axis=1)
            furthest = _REACH_WINDOW - 1 - np.argmax(reachable[:, ::-1], axis=1)
            step = np.where(can_reach[:, None], ahead[rows, furthest], 0.0)
            if not can_reach.all():
                nearest = _nearest(refs, lengths, current, progress)
                target = refs[rows, np.minimum(nearest + _OFF_PATH_LOOKAHEAD, lengths - 1)]
                clipped = np.clip(body_delta(current, target), -self.limits, self.limits)
                step = np.where(can_reach[:, None], step, clipped)
                progress = np.where(can_reach, progress, nearest)
            progress = np.where(can_reach & ~arrived, idx[rows, furthest], progress)
            step[arrived] = 0.0
            deltas[:, k] = step
            current = apply_waypoints_batch(current, step[:, None])[:, 0]
        return np.clip(deltas / self.limits, -1.0, 1.0).astype(np.float32)

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if self._padded is None:
            refs = [r if r is not None else np.zeros((1, 4)) for r in self._references]
            self._lengths = np.array([len(r) for r in refs], np.int64)
            padded = np.empty((len(refs), int(self._lengths.max()), 4))
            for i, r in enumerate(refs):
                padded[i, : len(r)] = r
                padded[i, len(r):] = r[-1]
            self._padded = padded
        return self._padded, self._lengths


class Oracle:
    """Expert for one episode (a :class:`BatchOracle` of one slot).

    :param reference: (M, 4) dense reference poses (world frame), ending at the goal.
    """

    def __init__(self, reference: np.ndarray, segment_len: int, step_m: float, step_yaw: float) -> None:
        self.reference = np.asarray(reference, dtype=np.float64)
        self.segment_len = segment_len
        self._batch = BatchOracle(1, segment_len, step_m, step_yaw)
        self._batch.set_reference(0, self.reference)
        self.limits = self._batch.limits

    def segment(self, pose: np.ndarray) -> np.ndarray:
        """Expert segment from ``pose`` (4,): (K, 4) float32 actions in normalised units."""
        return self._batch.segment(np.asarray(pose, dtype=np.float64)[None])[0]

    def rollout(self, start: np.ndarray, max_segments: int) -> np.ndarray:
        """The expert's own trajectory from ``start`` (see :func:`expert_rollouts`)."""
        return expert_rollouts([self.reference], np.asarray(start)[None], self.segment_len, self.limits,
                               max_segments)[0]


def expert_rollouts(references: list[np.ndarray], starts: np.ndarray, segment_len: int, limits: np.ndarray,
                    max_segments: int) -> list[np.ndarray]:
    """The expert's own trajectories for n episodes at once, each exactly what one episode's expert
    would fly alone.

    :param references: n dense (M_i, 4) world-frame reference paths.
    :param starts: (n, 4) start poses.
    :param limits: (4,) metres, metres, metres, radians per unit of normalised action.
    :return: per episode (1 + K * s, 4) poses after every waypoint, up to and including its stop segment
        (s <= ``max_segments``). This, not the dense reference, is the ground-truth path the nDTW metrics
        compare against: both then have one pose per waypoint, as in the benchmarks.
    """
    n = len(references)
    oracle = BatchOracle(n, segment_len, float(limits[0]), float(limits[3]))
    for i, reference in enumerate(references):
        oracle.set_reference(i, reference)
    current = np.array(starts, dtype=np.float64)
    paths = [[pose[None].copy()] for pose in current]  # copies: ``current`` moves on in place
    active = np.arange(n)
    for _ in range(max_segments):
        actions = oracle.segment(current[active], active)
        executed = apply_waypoints_batch(current[active], actions.astype(np.float64) * oracle.limits)
        current[active] = executed[:, -1]
        for row, i in enumerate(active):
            paths[i].append(executed[row])
        active = active[actions.reshape(len(active), -1).any(axis=1)]  # a zero segment is the stop
        if not len(active):
            break
    return [np.concatenate(p) for p in paths]


def _nearest(refs: np.ndarray, lengths: np.ndarray, poses: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Per slot, the index in ``[start, length)`` of the reference pose nearest to ``poses`` (n, 4)."""
    # The distance is frame-free, so the world-frame difference serves (no rotation into the body frame).
    d = refs - poses[:, None]
    xyz = d[..., :3]
    cost = np.sqrt(np.einsum("nmk,nmk->nm", xyz, xyz)) + _YAW_WEIGHT_M_PER_RAD * np.abs(wrap_angle(d[..., 3]))
    j = np.arange(refs.shape[1])
    cost[(j[None] < start[:, None]) | (j[None] >= lengths[:, None])] = np.inf
    return np.argmin(cost, axis=1)
