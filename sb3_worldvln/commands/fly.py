"""``sb3-worldvln fly``: fly a policy on a real (or, with ``--dry-run``, simulated) vehicle.

Real flights ask the operator to type ``go`` before every episode, never arm unless ``--allow-arming``
is given, and stop on Ctrl-C, on ``kill -USR1 <pid>`` or when ``--stop-file`` appears (hold position,
then the autopilot's Hold). ``--dry-run`` starts a simulated PX4 vehicle (documented PX4 behaviour,
see :mod:`~sb3_worldvln.envs.mavlink.vehicle_sim`) and a simulated camera in-process, so the whole loop
can be tried on a laptop.

A model fixes the env's frame size, context frames, segment length (K), instruction length and
vocabulary from its spaces, as ``eval`` does, so a model trained at 32x32 flies at 32x32; what cannot
be matched is said in one line and ``fly`` exits 2. The policy runs on ``--threads`` torch threads
(default 1): on a companion computer other processes compete for the cores, and a thread pool larger
than the free cores multiplies the decision time (``sb3-worldvln bench policy --compete``).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default="hover",
                        help="'hover', 'random', the path of an SB3 .zip saved by GRPO, PPO or sft, or "
                             "pretrained:NAME (a model shipped with the package)")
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
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads for the policy (default 1: other load cannot multiply its decision time)")
    parser.add_argument("--takeoff-altitude", type=float, default=2.5, help="m above home (with --allow-arming)")


BASELINES = ("hover", "random")


def _policy(spec: str, model, action_shape: tuple[int, ...], seed: int):
    rng = np.random.default_rng(seed)
    if spec == "hover":
        return lambda obs: np.zeros((1, *action_shape), np.float32)
    if spec == "random":
        return lambda obs: rng.uniform(-1, 1, (1, *action_shape)).astype(np.float32)
    return lambda obs: model.predict(obs, deterministic=True)[0]


def _load(args: argparse.Namespace) -> tuple[object | None, dict[str, int]]:
    """The model (None for a baseline) and the env fields its spaces fix.

    :raises ValueError: one line saying what the model needs that the vehicle env cannot give.
    """
    if args.model in BASELINES:
        return None, {}
    import torch

    from sb3_worldvln.checkpoints import load_model, model_env_config

    torch.set_num_threads(args.threads)
    model = load_model(args.model, device="cpu")
    try:
        return model, model_env_config(model)
    except ValueError as e:
        raise ValueError(f"cannot fly {args.model}: {e}") from e


def _check_spaces(model, config) -> None:
    """:raises ValueError: one line naming the first space the model and the vehicle env disagree on."""
    from sb3_worldvln.envs.spaces import action_space, observation_space

    if model is None:
        return
    mine, actions = observation_space(config).spaces, action_space(config)
    for key, space in model.observation_space.spaces.items():
        if key not in mine or mine[key] != space:
            raise ValueError(f"cannot fly this model: its observation {key!r} is {space}, the vehicle env gives "
                             f"{mine.get(key, 'nothing')}")
    if model.action_space != actions:
        raise ValueError(f"cannot fly this model: its action space is {model.action_space}, the vehicle env "
                         f"takes {actions}")


def run(args: argparse.Namespace) -> int:
    if args.threads < 1:
        print(f"sb3-worldvln fly: error: --threads {args.threads} must be >= 1")
        return 2
    try:
        model, fixed = _load(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"sb3-worldvln fly: error: {e}")
        return 2
    if fixed:
        print(f"model: {fixed['height']}x{fixed['width']} frames, {fixed['context_frames']} context frames, "
              f"K={fixed['segment_len']}, instructions of {fixed['instruction_len']} {fixed['tokenizer']} tokens "
              f"(from its spaces); {args.threads} torch thread(s)")
        from sb3_worldvln.vocabulary import warn_unknown_words

        warn_unknown_words(model, [args.instruction], "--instruction")
    return _fly(args, model, fixed)


def _fly(args: argparse.Namespace, model, fixed: dict[str, int]) -> int:
    from sb3_worldvln.envs.mavlink.camera import SimulatedCamera
    from sb3_worldvln.envs.mavlink.link import CommandError
    from sb3_worldvln.envs.mavlink.safety import Geofence, SafetyConfig
    from sb3_worldvln.envs.mavlink.vec_env import MAVLinkEnvConfig, MAVLinkVecEnv, OperatorRequired, VehicleParked
    from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig

    safety = SafetyConfig(max_speed_m_s=args.max_speed, allow_arming=args.allow_arming or args.dry_run,
                          stop_file=args.stop_file,
                          geofence=Geofence(radius_m=args.fence_radius, min_altitude_m=args.min_altitude,
                                            max_altitude_m=args.max_altitude))
    try:
        cfg = MAVLinkEnvConfig(connect=[args.connect], max_segments=args.max_segments, instruction=args.instruction,
                               signing_key=args.signing_key, log_dir=args.log_dir, safety=safety,
                               takeoff_altitude_m=args.takeoff_altitude, **fixed)
        _check_spaces(model, cfg)
    except ValueError as e:
        print(f"sb3-worldvln fly: error: {e}")
        return 2
    sim, camera = None, args.camera
    if args.dry_run:
        sim = SimVehicle(SimVehicleConfig(signing_key=args.signing_key,
                                          require_signing=args.signing_key is not None)).start()
        cfg.connect = [f"udpout://127.0.0.1:{sim.port}"]
        camera = lambda pose_fn: SimulatedCamera(pose_fn, cfg.height, cfg.width, seed=args.seed)  # noqa: E731
        print(f"dry run: simulated PX4 vehicle on udp port {sim.port}, simulated camera")

    def go_ahead(index: int, message: str) -> bool:
        if args.dry_run:
            print(f"[go-ahead] {message}: yes (dry run)")
            return True
        return input(f"[go-ahead] {message}. Type 'go' to fly: ").strip().lower() == "go"

    try:
        env = MAVLinkVecEnv(cfg, [camera], go_ahead=go_ahead)
    except BaseException:
        if sim is not None:
            sim.stop()
        raise
    env.vehicles[0].supervisor.install_signal_handler()
    policy = _policy(args.model, model, env.action_space.shape, args.seed)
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
    except (VehicleParked, OperatorRequired, CommandError) as e:
        print(f"stopped: {e}", file=sys.stderr)
        return 1
    finally:
        env.close()
        if sim is not None:
            sim.stop()
    return 0
