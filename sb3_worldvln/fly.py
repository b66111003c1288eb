"""``sb3-worldvln fly``: fly a policy on a real (or, with ``--dry-run``, simulated) vehicle.

Real flights ask the operator to type ``go`` before every episode, never arm unless ``--allow-arming``
is given, and stop on Ctrl-C, on ``kill -USR1 <pid>`` or when ``--stop-file`` appears (hold position,
then the autopilot's Hold). ``--dry-run`` starts a simulated PX4 vehicle and a simulated camera
in-process, so the whole loop can be tried on a laptop.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default="hover",
                        help="'hover', 'random', or the path of an SB3 .zip saved by GRPO, PPO or sft")
    parser.add_argument("--connect", default="udpin://127.0.0.1:14540", help="MAVLink URI of the vehicle")
    parser.add_argument("--camera", default="0", help="OpenCV source: device index, file or RTSP/HTTP URL")
    parser.add_argument("--instruction", required=True, help="what the vehicle should do")
    parser.add_argument("--dry-run", action="store_true", help="simulated vehicle and camera, in-process")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--max-segments", type=int, default=20)
    parser.add_argument("--max-speed", type=float, default=1.0, help="m/s (safety limit)")
    parser.add_argument("--fence-radius", type=float, default=10.0, help="cylinder geofence radius, m")
    parser.add_argument("--min-altitude", type=float, default=1.0)
    parser.add_argument("--max-altitude", type=float, default=10.0)
    parser.add_argument("--allow-arming", action="store_true", help="let the env arm and take off")
    parser.add_argument("--signing-key", default=None, help="MAVLink 2 signing secret (hex key or passphrase)")
    parser.add_argument("--stop-file", default=None, help="emergency stop when this file appears")
    parser.add_argument("--log-dir", default="flight_logs")
    parser.add_argument("--seed", type=int, default=0)


def _policy(spec: str, action_shape: tuple[int, ...], seed: int):
    rng = np.random.default_rng(seed)
    if spec == "hover":
        return lambda obs: np.zeros((1, *action_shape), np.float32)
    if spec == "random":
        return lambda obs: rng.uniform(-1, 1, (1, *action_shape)).astype(np.float32)
    from sb3_worldvln.checkpoints import load_model

    model = load_model(spec, device="cpu")
    return lambda obs: model.predict(obs, deterministic=True)[0]


def run(args: argparse.Namespace) -> int:
    from sb3_worldvln.envs.mavlink.camera import SimulatedCamera
    from sb3_worldvln.envs.mavlink.safety import Geofence, SafetyConfig
    from sb3_worldvln.envs.mavlink.vec_env import MAVLinkEnvConfig, MAVLinkVecEnv, VehicleParked
    from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig

    sim = None
    safety = SafetyConfig(max_speed_m_s=args.max_speed, allow_arming=args.allow_arming or args.dry_run,
                          stop_file=args.stop_file,
                          geofence=Geofence(radius_m=args.fence_radius, min_altitude_m=args.min_altitude,
                                            max_altitude_m=args.max_altitude))
    connect, camera = args.connect, args.camera
    if args.dry_run:
        sim = SimVehicle(SimVehicleConfig(signing_key=args.signing_key,
                                          require_signing=args.signing_key is not None)).start()
        connect = f"udpout://127.0.0.1:{sim.port}"
        camera = lambda pose_fn: SimulatedCamera(pose_fn, seed=args.seed)  # noqa: E731
        print(f"dry run: simulated PX4 vehicle on udp port {sim.port}, simulated camera")

    def go_ahead(index: int, message: str) -> bool:
        if args.dry_run:
            print(f"[go-ahead] {message}: yes (dry run)")
            return True
        return input(f"[go-ahead] {message}. Type 'go' to fly: ").strip().lower() == "go"

    cfg = MAVLinkEnvConfig(connect=[connect], max_segments=args.max_segments, instruction=args.instruction,
                           signing_key=args.signing_key, log_dir=args.log_dir, safety=safety)
    env = MAVLinkVecEnv(cfg, [camera], go_ahead=go_ahead)
    env.vehicles[0].supervisor.install_signal_handler()
    policy = _policy(args.model, env.action_space.shape, args.seed)
    t0 = time.monotonic()
    try:
        obs = env.reset()
        for episode in range(args.episodes):
            for segment in range(args.max_segments):
                obs, _, dones, infos = env.step(policy(obs))
                s = env.vehicles[0].link.state
                print(f"ep {episode} seg {segment:3d} t={time.monotonic() - t0:6.1f}s "
                      f"state={np.round(obs['state'][0, :3], 2)} mode={s.mode} armed={s.armed} "
                      f"battery={s.battery_pct:.0f}% events={[e['event'] for e in infos[0]['safety_events']]}")
                if dones[0]:
                    print(f"episode {episode} ended: {infos[0]['end_reason']}")
                    break
            if env.parked[0]:
                print(f"vehicle parked: {env.parked[0]}")
                break
    except KeyboardInterrupt:
        env.emergency_stop("ctrl-c")
        time.sleep(0.3)
        print("emergency stop: holding")
        return 130
    except VehicleParked as e:
        print(f"stopped: {e}", file=sys.stderr)
        return 1
    finally:
        env.close()
        if sim is not None:
            sim.stop()
    return 0
