"""Benchmark metrics of the UAV-Flow and IndoorUAV protocols (numpy, pure functions).

Units: positions in metres, yaw in radians (counter-clockwise from +x), unless a name says ``_deg``.
A pose is ``(x, y, z, yaw)``; a trajectory is ``(N, 4)`` poses, the start pose included.

* UAV-Flow (WorldVLN's evaluation): success = final position error <= 3.0 m and yaw error <= 10
  degrees; also SR@1m (position error <= 1 m), NE (mean final position error) and nDTW.
* IndoorUAV: success = position error < 0.5 m and yaw error < 45 degrees (strict inequalities, as
  stated by the benchmark); NDTW weighted over position and yaw (:func:`weighted_ndtw`).
* nDTW (Ilharco et al. 2019, "General Evaluation for Instruction Conditioned Navigation using
  Dynamic Time Warping"): ``exp(-DTW(R, Q) / (|R| d_th))`` with ``d_th = 3 m``; SDTW = success x nDTW.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numba
import numpy as np

UAVFLOW_MAX_POSITION_ERROR_M = 3.0
UAVFLOW_MAX_YAW_ERROR_RAD = float(np.deg2rad(10.0))
INDOOR_MAX_POSITION_ERROR_M = 0.5
INDOOR_MAX_YAW_ERROR_RAD = float(np.deg2rad(45.0))
SR_1M_RADIUS_M = 1.0
NDTW_THRESHOLD_M = 3.0
INDOOR_POSITION_SCALE_M = 2.2
"""IndoorUAV's w_pos divides L_pos by 2.2 m, putting metres of path and radians of turn on one scale."""
SUITES = ("uavflow", "indoor")

DistanceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Angle(s) wrapped to ``[-pi, pi]``, radians.

    Angles already in range come back bit-identical (a modulo would round 10 degrees to slightly
    less, which matters at the success thresholds).
    """
    angle = np.asarray(angle, dtype=np.float64)
    return angle - 2.0 * np.pi * np.round(angle / (2.0 * np.pi))


def position_error(final_xyz: np.ndarray, goal_xyz: np.ndarray) -> float | np.ndarray:
    """Euclidean distance between ``(..., 3)`` positions, metres (a float for single positions)."""
    err = np.linalg.norm(np.asarray(final_xyz, float) - np.asarray(goal_xyz, float), axis=-1)
    return float(err) if err.ndim == 0 else err


def yaw_error(final_yaw: np.ndarray | float, goal_yaw: np.ndarray | float) -> float | np.ndarray:
    """Absolute yaw difference wrapped to ``[0, pi]``, radians (a float for scalar inputs)."""
    err = np.abs(wrap_angle(np.asarray(final_yaw, float) - np.asarray(goal_yaw, float)))
    return float(err) if err.ndim == 0 else err


def success_parts(pos_err_m: float, yaw_err_rad: float, suite: str) -> tuple[bool, bool]:
    """The two halves of a suite's success rule: (position error within it, yaw error within it).

    Which half an episode misses tells a policy that ends in the wrong place from one that ends there
    facing the wrong way (the eval report's ``position_ok`` / ``yaw_ok`` rates).
    """
    if suite == "uavflow":
        return bool(pos_err_m <= UAVFLOW_MAX_POSITION_ERROR_M), bool(yaw_err_rad <= UAVFLOW_MAX_YAW_ERROR_RAD)
    if suite == "indoor":
        return bool(pos_err_m < INDOOR_MAX_POSITION_ERROR_M), bool(yaw_err_rad < INDOOR_MAX_YAW_ERROR_RAD)
    raise ValueError(f"suite={suite!r} is not valid; choose one of {SUITES}")


def uavflow_success(pos_err_m: float, yaw_err_rad: float) -> bool:
    """UAV-Flow rule (WorldVLN's evaluation): position error <= 3.0 m and yaw error <= 10 degrees."""
    return all(success_parts(pos_err_m, yaw_err_rad, "uavflow"))


def success_within(pos_err_m: float, radius_m: float) -> bool:
    """Position-only success: the final position lies within ``radius_m`` (inclusive); SR@1m uses 1.0."""
    return bool(pos_err_m <= radius_m)


def indoor_success(pos_err_m: float, yaw_err_rad: float) -> bool:
    """IndoorUAV rule: position error < 0.5 m and yaw error < 45 degrees (both strict)."""
    return all(success_parts(pos_err_m, yaw_err_rad, "indoor"))


def euclidean_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise Euclidean distances of ``a (N, D)`` and ``b (M, D)`` -> ``(N, M)``."""
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)


def angle_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise wrapped angle distances of yaws ``a (N, 1)`` and ``b (M, 1)`` -> ``(N, M)`` in [0, pi]."""
    return np.abs(wrap_angle(a[:, None, 0] - b[None, :, 0]))


@numba.njit(cache=True)
def _accumulate(cost: np.ndarray) -> float:  # pragma: no cover - compiled
    n, m = cost.shape
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            acc[i, j] = cost[i - 1, j - 1] + min(acc[i - 1, j - 1], acc[i - 1, j], acc[i, j - 1])
    return acc[n, m]


def dtw(reference: np.ndarray, query: np.ndarray, dist: DistanceFn = euclidean_distances) -> float:
    """Dynamic time warping distance between sequences ``reference (N, D)`` and ``query (M, D)``.

    The sum of ``dist`` over the cheapest monotone alignment that pairs the first points together
    and the last points together (steps (1, 0), (0, 1), (1, 1)).

    :param dist: pairwise distance ``(a (N, D), b (M, D)) -> (N, M)``; Euclidean by default.
    """
    reference = _as_sequence(reference, "reference")
    query = _as_sequence(query, "query")
    if reference.shape[1] != query.shape[1]:
        raise ValueError(f"reference has {reference.shape[1]} dims per point, query {query.shape[1]}")
    return float(_accumulate(np.ascontiguousarray(dist(reference, query), dtype=np.float64)))


def ndtw(reference_xyz: np.ndarray, query_xyz: np.ndarray, d_th: float = NDTW_THRESHOLD_M) -> float:
    """Normalised DTW (Ilharco et al. 2019): ``exp(-DTW(R, Q) / (|R| d_th))`` in (0, 1].

    :param reference_xyz: ``(N, 3)`` reference path, metres.
    :param query_xyz: ``(M, 3)`` executed path, metres.
    :param d_th: success threshold distance, metres (3 m in UAV-Flow-style evaluation).
    """
    reference_xyz = _as_sequence(reference_xyz, "reference_xyz")
    return float(np.exp(-dtw(reference_xyz, query_xyz) / (len(reference_xyz) * d_th)))


def sdtw(success: bool, ndtw_value: float) -> float:
    """Success-weighted nDTW: ``ndtw_value`` if the episode succeeded, else 0."""
    return float(ndtw_value) if success else 0.0


def path_length(xyz: np.ndarray) -> float:
    """Sum of segment lengths of an ``(N, 3)`` path, metres."""
    xyz = _as_sequence(xyz, "xyz")
    return float(np.linalg.norm(np.diff(xyz, axis=0), axis=-1).sum())


def total_turn(yaw: np.ndarray) -> float:
    """Sum of absolute wrapped yaw changes along an ``(N,)`` yaw sequence, radians."""
    return float(np.abs(wrap_angle(np.diff(np.asarray(yaw, float)))).sum())


def weighted_ndtw(reference: np.ndarray, query: np.ndarray) -> dict[str, float]:
    """IndoorUAV's NDTW weighted over position and yaw.

    ``nDTW_pos = exp(-DTW_pos / L_pos)``, ``nDTW_yaw = exp(-DTW_yaw / L_yaw)`` (DTW_yaw with the
    wrapped angle distance), ``w_pos = (L_pos / 2.2) / (L_pos / 2.2 + L_yaw)``,
    ``NDTW = w_pos nDTW_pos + (1 - w_pos) nDTW_yaw``, where ``L_pos`` is the reference's path length
    (metres) and ``L_yaw`` its total absolute yaw change (radians).

    Degenerate references take the formula's limits, so no division by zero happens: with
    ``L = 0`` the term's nDTW is 1 if its DTW is 0 and 0 otherwise (the limit of ``exp(-DTW / L)`` as
    ``L -> 0+``); a pure rotation (``L_pos = 0``) gets ``w_pos = 0``, so NDTW = nDTW_yaw, a pure
    translation ``w_pos = 1``; a reference with neither (a hover) weighs both terms equally.
    DTW sums over points, so reference and query should be sampled at the same spacing (the env's
    per-waypoint poses).

    :param reference: ``(M, 4)`` reference poses ``(x, y, z, yaw)``.
    :param query: ``(N, 4)`` executed poses.
    :return: ``{"ndtw_weighted", "ndtw_pos", "ndtw_yaw", "w_pos"}``, plain floats.
    """
    reference = _as_poses(reference, "reference")
    query = _as_poses(query, "query")
    l_pos = path_length(reference[:, :3])
    l_yaw = total_turn(reference[:, 3])
    ndtw_pos = _normalised(dtw(reference[:, :3], query[:, :3]), l_pos)
    ndtw_yaw = _normalised(dtw(reference[:, 3:], query[:, 3:], angle_distances), l_yaw)
    scaled_pos = l_pos / INDOOR_POSITION_SCALE_M
    w_pos = scaled_pos / (scaled_pos + l_yaw) if scaled_pos + l_yaw > 0 else 0.5
    return {
        "ndtw_weighted": float(w_pos * ndtw_pos + (1.0 - w_pos) * ndtw_yaw),
        "ndtw_pos": ndtw_pos,
        "ndtw_yaw": ndtw_yaw,
        "w_pos": float(w_pos),
    }


def episode_metrics(trajectory: np.ndarray, reference: np.ndarray, goal: np.ndarray, suite: str) -> dict:
    """All metrics of one episode, as plain Python floats and bools (JSON-serialisable).

    :param trajectory: ``(N, 4)`` executed poses, start included; the last one is the final pose.
    :param reference: ``(M, 4)`` reference (expert) poses, start included.
    :param goal: ``(4,)`` goal pose.
    :param suite: ``"uavflow"`` (success <= 3 m and <= 10 degrees) or ``"indoor"`` (< 0.5 m and < 45
        degrees; adds the weighted NDTW keys).
    :return: ``position_error`` (m), ``yaw_error_deg``, ``success`` and its two halves ``position_ok``
        and ``yaw_ok`` (:func:`success_parts`), ``success_1m``, ``ne`` (m, equal
        to ``position_error``; averaged it is the benchmarks' NE), ``ndtw``, ``sdtw`` and, for
        ``"indoor"``, ``ndtw_weighted``, ``ndtw_pos``, ``ndtw_yaw``, ``w_pos``.
    """
    if suite not in SUITES:
        raise ValueError(f"suite={suite!r} is not valid; choose one of {SUITES}")
    trajectory = _as_poses(trajectory, "trajectory")
    reference = _as_poses(reference, "reference")
    goal = np.asarray(goal, dtype=np.float64)
    if goal.shape != (4,) or not np.all(np.isfinite(goal)):
        raise ValueError(f"goal must be a finite (4,) pose (x, y, z, yaw), got {goal!r}")
    pos_err = float(position_error(trajectory[-1, :3], goal[:3]))
    yaw_err = float(yaw_error(trajectory[-1, 3], goal[3]))
    position_ok, yaw_ok = success_parts(pos_err, yaw_err, suite)
    success = position_ok and yaw_ok
    ndtw_value = ndtw(reference[:, :3], trajectory[:, :3])
    out = {
        "position_error": pos_err,
        "yaw_error_deg": float(np.degrees(yaw_err)),
        "success": success,
        "position_ok": position_ok,
        "yaw_ok": yaw_ok,
        "success_1m": success_within(pos_err, SR_1M_RADIUS_M),
        "ne": pos_err,
        "ndtw": ndtw_value,
        "sdtw": sdtw(success, ndtw_value),
    }
    if suite == "indoor":
        out.update(weighted_ndtw(reference, trajectory))
    return out


_MEAN_KEYS = {"ne": "ne", "ndtw": "ndtw", "sdtw": "sdtw", "ndtw_weighted": "ndtw_weighted"}
_PERCENT_KEYS = {"sr": "success", "sr_1m": "success_1m"}
# Percentages reported where every episode has the field (records written before it existed do not).
_OPTIONAL_PERCENT_KEYS = {"position_ok": "position_ok", "yaw_ok": "yaw_ok"}


def aggregate(per_episode: Sequence[dict], key: str | None = None) -> dict:
    """Table statistics of many episodes, per group and overall.

    :param per_episode: one flat dict per episode holding the :func:`episode_metrics` keys and,
        when grouping, the group key (e.g. ``{**info["metrics"], "class_id": info["class_id"]}``).
    :param key: episode field to group by (``"class_id"``, ``"difficulty"``), or None for overall only.
    :return: ``{"groups": {group: stats} (sorted by group), "overall": stats, "group_mean": stats}``
        where stats = ``{"n", "sr", "sr_1m"}`` (SR in percent) plus, where every episode has the field,
        ``position_ok`` and ``yaw_ok`` (percent within each half of the success rule) and the means of
        ``ne`` (metres), ``ndtw``, ``sdtw`` and ``ndtw_weighted`` (fractions in [0, 1]).
        ``overall`` averages episodes (the papers' "Average" column: 79.12 for WorldVLN on UAV-Flow is
        the episode-weighted mean of its classes); ``group_mean`` averages the groups' stats.
    """
    if len(per_episode) == 0:
        raise ValueError("aggregate needs at least one episode")
    groups: dict = {}
    if key is not None:
        for i, ep in enumerate(per_episode):
            if key not in ep:
                raise ValueError(f"episode {i} has no {key!r} to group by; its keys: {sorted(ep)}")
            groups.setdefault(ep[key], []).append(ep)
    group_stats = {g: _stats(groups[g]) for g in sorted(groups, key=str)}
    out = {"groups": group_stats, "overall": _stats(per_episode)}
    if group_stats:
        shared = set.intersection(*(set(s) for s in group_stats.values())) - {"n"}
        out["group_mean"] = {"n": len(group_stats)}
        out["group_mean"].update(
            {k: float(np.mean([s[k] for s in group_stats.values()])) for k in sorted(shared)}
        )
    else:
        out["group_mean"] = out["overall"]
    return out


def _stats(episodes: Sequence[dict]) -> dict:
    stats: dict = {"n": len(episodes)}
    for name, field in _PERCENT_KEYS.items():
        if not all(field in ep for ep in episodes):
            raise ValueError(f"every episode needs {field!r} (from episode_metrics) to compute {name}")
        stats[name] = 100.0 * float(np.mean([bool(ep[field]) for ep in episodes]))
    for name, field in _OPTIONAL_PERCENT_KEYS.items():
        if all(field in ep for ep in episodes):
            stats[name] = 100.0 * float(np.mean([bool(ep[field]) for ep in episodes]))
    for name, field in _MEAN_KEYS.items():
        if all(field in ep for ep in episodes):
            stats[name] = float(np.mean([ep[field] for ep in episodes]))
    return stats


def _normalised(dtw_value: float, length: float) -> float:
    if length > 0:
        return float(np.exp(-dtw_value / length))
    return 1.0 if dtw_value == 0 else 0.0


def _as_sequence(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"{name} must be a non-empty (N, D) array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} holds NaN or inf")
    return x


def _as_poses(x: np.ndarray, name: str) -> np.ndarray:
    x = _as_sequence(x, name)
    if x.shape[1] != 4:
        raise ValueError(f"{name} must be (N, 4) poses (x, y, z, yaw), got shape {x.shape}")
    return x
