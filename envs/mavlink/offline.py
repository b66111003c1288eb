"""Fly segments in simulated time: the env's planning, the link's setpoint ramp and guard, and the
simulated vehicle's physics, stepped without sockets so thousands of segments take seconds.

It flies :meth:`MAVLinkVecEnv.step`'s rules for one vehicle (the env's ``plan_segment``, the chained and
guarded waypoints, ``waypoint_timeout`` and ``waypoint_reached``; the link's ramped and guarded setpoint
streamed at ``setpoint_hz``) so the geofence's worst margin under inertia can be measured
over many adversarial segments; the closed-loop tests over real sockets check that the env does the
same.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from sb3_worldvln.envs.mavlink.geometry import chain_waypoints, enu_to_ned, ned_to_enu
from sb3_worldvln.envs.mavlink.link import SetpointRamp
from sb3_worldvln.envs.mavlink.safety import TargetGuard
from sb3_worldvln.envs.mavlink.vec_env import MAVLinkEnvConfig, plan_segment, waypoint_reached, waypoint_timeout
from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig


@dataclass
class OfflineResult:
    """``worst_margin_m``: the smallest signed distance of the vehicle to the env's geofence boundary
    (negative = a breach); ``segments``, ``simulated_s``, ``clipped`` (setpoints the guard clipped)."""

    worst_margin_m: float
    segments: int
    simulated_s: float
    clipped: int


def fly_offline(actions: Iterable[np.ndarray], config: MAVLinkEnvConfig, vehicle: SimVehicleConfig,
                setpoint_hz: float = 20.0, physics_hz: float = 50.0) -> OfflineResult:
    """Fly each ``(K, 4)`` action from a hover at ``config.takeoff_altitude_m`` above the origin.

    :param actions: finite ``(K, 4)`` actions (as a policy would give one vehicle).
    :param config: the env's config (its safety limits, geofence, step sizes and tolerances).
    :param vehicle: the simulated vehicle's config (its limits and inertia).
    """
    c, s = config, config.safety
    sim = SimVehicle(vehicle)
    try:
        sim.armed, sim.mode = True, "OFFBOARD"
        sim.position[:] = (0.0, 0.0, -c.takeoff_altitude_m)
        guard = TargetGuard(s)
        ramp = SetpointRamp(s.max_speed_m_s, s.max_accel_m_s2, s.max_yaw_rate_deg_s)
        ramp.reset(np.array([*sim.position, sim.yaw]))
        goal_ned = ramp.setpoint.copy()
        dt, every = 1.0 / physics_hz, max(1, round(physics_hz / setpoint_hz))
        t, tick, worst, n = 0.0, 0, math.inf, 0
        sent = ramp.setpoint.copy()
        for action in actions:
            deltas, _, stop = plan_segment(np.asarray(action, dtype=np.float64), c)
            n += 1
            if stop:
                continue
            for target in chain_waypoints(ned_to_enu(goal_ned), deltas):
                guarded = guard(enu_to_ned(target))
                if guarded is None:
                    continue
                goal_ned, deadline = guarded, t + waypoint_timeout(goal_ned, guarded, c)
                while t < deadline:
                    if tick % every == 0:
                        sp = guard(ramp.step(goal_ned, dt * every))
                        sent = sp if sp is not None else sent
                    sim.step_offline(dt, t, setpoint=sent if tick % every == 0 else None)
                    t, tick = t + dt, tick + 1
                    worst = min(worst, s.geofence.margin(sim.position))
                    if waypoint_reached(sim.position, sim.yaw, goal_ned, c):
                        break
        return OfflineResult(worst_margin_m=float(worst), segments=n, simulated_s=t, clipped=guard.clipped)
    finally:
        sim.stop()
