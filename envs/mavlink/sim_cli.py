"""``sb3-worldvln sim-vehicle``: run a simulated PX4 / ArduPilot vehicle in the foreground.

By default it follows the autopilots' documented behaviour (see :mod:`.vehicle_sim`); ``--lenient``
keeps the older, forgiving one for quick experiments.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", default="udpin://127.0.0.1:14550",
                        help="udpin://127.0.0.1:PORT (companion sends first) or udpout://127.0.0.1:PORT "
                             "(like PX4 SITL sending to 14540)")
    parser.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4")
    parser.add_argument("--lenient", action="store_true",
                        help="forgiving vehicle: OFFBOARD without the 1 s pre-stream, extra HEARTBEATs on "
                             "changes, relative takeoff altitude, no inertia")
    parser.add_argument("--mis-takeoff-alt", type=float, default=2.5,
                        help="PX4 MIS_TAKEOFF_ALT: minimum and default takeoff height above home, m")
    parser.add_argument("--packet-loss", type=float, default=0.0)
    parser.add_argument("--latency", type=float, default=0.0, help="seconds, each way")
    parser.add_argument("--signing-key", default=None)
    parser.add_argument("--require-signing", action="store_true")
    parser.add_argument("--duration", type=float, default=None, help="seconds (default: until Ctrl-C)")


def run(args: argparse.Namespace) -> int:
    from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig

    sim = SimVehicle(SimVehicleConfig(flavour=args.flavour, uri=args.connect, packet_loss=args.packet_loss,
                                      latency_s=args.latency, signing_key=args.signing_key,
                                      require_signing=args.require_signing, lenient=args.lenient,
                                      mis_takeoff_alt_m=args.mis_takeoff_alt))
    kind = "lenient" if args.lenient else "documented-behaviour"
    print(f"simulated {args.flavour} vehicle ({kind}) on {args.connect} (port {sim.port}); Ctrl-C stops",
          flush=True)
    try:
        sim.run(duration_s=args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
    return 0
