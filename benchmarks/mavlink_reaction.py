"""Reaction times of the MAVLink safety layer on loopback: link loss -> hold, emergency stop -> hold.

Each trial flies a simulated PX4 vehicle in OFFBOARD toward a goal, then injects the fault and measures
(monotonic clock) fault -> supervisor response, fault -> hold setpoint sent, and (e-stop) fault ->
HEARTBEAT confirming the autopilot's Hold. Prints a table and writes JSON.

    python benchmarks/mavlink_reaction.py --trials 5 --json mavlink_reaction.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from sb3_worldvln.envs.mavlink.link import LinkConfig, MAVLinkLink
from sb3_worldvln.envs.mavlink.safety import SafetyConfig
from sb3_worldvln.envs.mavlink.supervisor import SafetySupervisor
from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig


def _trial(fault: str) -> dict:
    sim = SimVehicle(SimVehicleConfig(max_speed_m_s=6, max_accel_m_s2=6)).start()
    link = MAVLinkLink(LinkConfig(uri=f"udpout://127.0.0.1:{sim.port}", max_speed_m_s=3, accel_m_s2=4))
    try:
        link.connect()
        sup = SafetySupervisor(link, SafetyConfig())
        link.start_streaming()
        time.sleep(0.6)
        link.set_mode("OFFBOARD")
        link.arm()
        link.set_goal(np.array([0.0, 0.0, -2.0, 0.0]))
        link.wait_for(lambda s: s.position[2] < -1.8, 5.0, "climb")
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
            link.wait_for(lambda s: s.mode == "HOLD", 3.0, "Hold confirmed")
            out["hold_mode_confirmed_s"] = time.monotonic() - t0
        return out
    finally:
        link.close()
        sim.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    results = {}
    for fault in ("link_loss", "estop"):
        trials = [_trial(fault) for _ in range(args.trials)]
        results[fault] = {k: {"median": float(np.median([t[k] for t in trials])),
                              "max": float(np.max([t[k] for t in trials]))} for k in trials[0]}
    print(f"{'fault':10s} {'measure':22s} {'median s':>9s} {'max s':>7s}")
    for fault, measures in results.items():
        for k, v in measures.items():
            print(f"{fault:10s} {k:22s} {v['median']:9.3f} {v['max']:7.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"trials": args.trials, "results": results}, f, indent=2)


if __name__ == "__main__":
    main()
