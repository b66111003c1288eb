"""``sb3-worldvln bench mavlink``: reaction times of the MAVLink stack on loopback against the
documented-behaviour simulated vehicle.

Measured (monotonic clock), each over ``--trials`` fresh vehicles:

* ``reset``: a fresh :class:`MAVLinkVecEnv` on a disarmed PX4 vehicle: ``reset()`` (arm, takeoff to
  2.5 m waited until finished, the 1.5 s pre-stream, OFFBOARD confirmed by a 1 Hz HEARTBEAT), then the
  first segment (K = 4 waypoints of 0.5 m forward) until its ``step`` returns;
* ``link_loss``: fault -> supervisor response and -> hold setpoint sent, while flying toward a goal;
* ``estop``: :meth:`emergency_stop` -> hold setpoint, and -> HEARTBEAT confirming the autopilot's Hold;
* ``fence``: the worst geofence margin over ``--segments`` adversarial segments flown in simulated time
  with the vehicle's inertia (:mod:`sb3_worldvln.envs.mavlink.offline`).

Prints a table and, with ``--json``, writes one report (a JSON object, not a list of records)::

    sb3-worldvln bench mavlink --trials 5 --json benchmarks/results/mavlink_reaction.json
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import numpy as np

from sb3_worldvln.bench.common import positive_int, print_table, write_json


class _BlankCamera:
    """32x32 black frames: the benchmark times the flight stack, not a renderer."""

    def read(self):
        return np.zeros((32, 32, 3), np.uint8), time.monotonic()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=positive_int, default=5, help="fresh vehicles per case (%(default)s)")
    parser.add_argument("--segments", type=positive_int, default=1000,
                        help="adversarial segments for the fence margin (%(default)s)")


def _reset_trial() -> dict:
    from sb3_worldvln.envs.mavlink.link import CommandError
    from sb3_worldvln.envs.mavlink.safety import SafetyConfig
    from sb3_worldvln.envs.mavlink.vec_env import MAVLinkEnvConfig, MAVLinkVecEnv
    from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig

    sim = SimVehicle(SimVehicleConfig()).start()
    cfg = MAVLinkEnvConfig(connect=[f"udpout://127.0.0.1:{sim.port}"], height=32, width=32, segment_len=4,
                           context_frames=3, log_dir=None, safety=SafetyConfig(allow_arming=True))
    env = MAVLinkVecEnv(cfg, [_BlankCamera()], go_ahead=lambda i, m: True)
    try:
        t0 = time.monotonic()
        try:
            env.reset()
        except CommandError as e:  # counted: the first reset must work on a fresh env
            print(f"first reset failed: {e}")
            return {"first_try": False}
        t_reset = time.monotonic()
        action = np.zeros((1, 4, 4), np.float32)
        action[..., 0] = 1.0
        env.step(action)
        return {"reset_s": t_reset - t0, "reset_to_first_segment_done_s": time.monotonic() - t0,
                "first_try": True}
    finally:
        env.close()
        sim.stop()


def _fault_trial(fault: str) -> dict:
    from sb3_worldvln.envs.mavlink.link import LinkConfig, MAVLinkLink
    from sb3_worldvln.envs.mavlink.safety import SafetyConfig
    from sb3_worldvln.envs.mavlink.supervisor import SafetySupervisor
    from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig

    sim = SimVehicle(SimVehicleConfig(max_speed_m_s=6, max_accel_m_s2=6)).start()
    link = MAVLinkLink(LinkConfig(uri=f"udpout://127.0.0.1:{sim.port}", max_speed_m_s=3, accel_m_s2=4))
    try:
        link.connect()
        sup = SafetySupervisor(link, SafetyConfig())
        link.enter_offboard(1.5)
        link.arm()
        link.set_goal(np.array([0.0, 0.0, -2.0, 0.0]))
        link.wait_for(lambda s: s.position[2] < -1.8, 8.0, "climb")
        sup.engage("OFFBOARD")
        link.set_goal(np.array([6.0, 0.0, -2.0, 0.0]))
        time.sleep(0.5)
        t0 = time.monotonic()
        if fault == "link_loss":
            sim.drop_link(1.5)
        else:
            sup.emergency_stop()
        link.wait_for(lambda s: sup.active and link.last_hold_time >= t0, 2.0, "response")
        out = {"response_s": sup.last_response_time - t0, "hold_setpoint_s": link.last_hold_time - t0}
        if fault == "estop":
            link.wait_for(lambda s: s.mode == "HOLD", 4.0, "Hold confirmed")
            out["hold_mode_confirmed_s"] = time.monotonic() - t0
        return out
    finally:
        link.close()
        sim.stop()


def _fence(segments: int) -> dict:
    from sb3_worldvln.envs.mavlink.offline import fly_offline
    from sb3_worldvln.envs.mavlink.safety import Geofence, SafetyConfig
    from sb3_worldvln.envs.mavlink.vec_env import MAVLinkEnvConfig
    from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicleConfig

    fence = Geofence(radius_m=3.0, min_altitude_m=1.0, max_altitude_m=4.0, margin_m=0.5)
    cfg = MAVLinkEnvConfig(segment_len=4, takeoff_altitude_m=2.0, log_dir=None,
                           safety=SafetyConfig(max_speed_m_s=4.0, max_accel_m_s2=6.0, max_yaw_rate_deg_s=180.0,
                                               geofence=fence))
    rng = np.random.default_rng(0)
    actions = (np.tile([1.0, rng.uniform(-1, 1), rng.choice([-1.0, 1.0]), rng.uniform(-1, 1)], (4, 1))
               for _ in range(segments))
    t0 = time.monotonic()
    result = fly_offline(actions, cfg, SimVehicleConfig(max_speed_m_s=5.0, max_accel_m_s2=4.0))
    return {"segments": result.segments, "worst_margin_m": result.worst_margin_m, "fence_margin_m": fence.margin_m,
            "simulated_s": result.simulated_s, "wall_s": time.monotonic() - t0, "clipped_setpoints": result.clipped}


def _summary(trials: list[dict]) -> dict:
    trials = [t for t in trials if t.get("first_try", True)]
    return {k: {"median": float(np.median([t[k] for t in trials])), "max": float(np.max([t[k] for t in trials]))}
            for k in trials[0] if k != "first_try"}


def run(args: argparse.Namespace) -> int:
    resets = [_reset_trial() for _ in range(args.trials)]
    results = {"reset": _summary(resets)}
    for fault in ("link_loss", "estop"):
        results[fault] = _summary([_fault_trial(fault) for _ in range(args.trials)])
    fence = _fence(args.segments)
    # Milliseconds in the table (print_table keeps one decimal); seconds in the report.
    print_table([{"case": case, "measure": k, "median_ms": 1e3 * v["median"], "max_ms": 1e3 * v["max"]}
                 for case, measures in results.items() for k, v in measures.items()],
                ["case", "measure", "median_ms", "max_ms"])
    print(f"fence: worst margin {fence['worst_margin_m']:.3f} m (guard margin {fence['fence_margin_m']} m) over "
          f"{fence['segments']} adversarial segments, {fence['simulated_s']:.0f} s simulated in "
          f"{fence['wall_s']:.1f} s")
    write_json(args.json, {"trials": args.trials, "vehicle": "SimVehicle, documented PX4 behaviour (lenient=False)",
                           "first_reset_succeeded": f"{sum(r['first_try'] for r in resets)} of {len(resets)}",
                           "results": results, "fence": fence, "python": sys.version.split()[0],
                           "machine": platform.machine()})
    return 0
