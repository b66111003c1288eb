"""``MAVLinkVecEnv``: N real (or simulated) vehicles as one SB3 VecEnv, safe by default.

Observation and action spaces are those of the simulator envs, so a policy trained there flies
unchanged:

===============  ===================================  ==========================================
key              space                                content
===============  ===================================  ==========================================
``frames``       Box(0, 255, (1 + C, H, W, 3), uint8)  first frame of the episode, then the C most
                                                      recent camera frames, oldest first
``instruction``  Box(0, V - 1, (L,), int64)           ``text.tokenize(instruction, L, V, tokenizer)``
``state``        Box(-inf, inf, (6,), float32)        position relative to the episode start in the
                                                      start heading's frame, sin/cos relative yaw,
                                                      segment index / max_segments (from telemetry)
===============  ===================================  ==========================================

Action: Box(-1, 1, (K, 4), float32), K body-frame waypoints (dx fwd, dy left, dz up, dyaw ccw) scaled
by ``step_m`` and ``step_yaw_deg``; values outside [-1, 1] are clipped, and a NaN or infinity anywhere
raises ``ValueError`` naming its index before anything is commanded (the hold setpoint keeps
streaming), the simulator's contract. A step clamps the segment (:func:`~.safety.clamp_segment`), chains
it from the previous *commanded* goal into absolute LOCAL_NED targets (:mod:`.geometry`), guards each
(geofence, altitude), and flies them one by one: a waypoint is done within ``waypoint_tolerance_m`` /
``waypoint_tolerance_deg`` or after its timeout; a frame is captured after each, so a step returns K
new frames. Reward is 0 (nothing measures success on a real flight); ``info`` has ``instruction``,
``safety_events`` and, at the episode end, ``trajectory`` (N, 4) world poses and ``end_reason``
(``"stop"``, ``"max_segments"``, or a safety reason).

Episode start: unless airborne, arm and take off (needs ``safety.allow_arming``): PX4 gets
``MAV_CMD_NAV_TAKEOFF`` with param7 = home AMSL + ``takeoff_altitude_m`` (PX4 reads it as AMSL and
raises it to home + ``MIS_TAKEOFF_ALT`` when lower, so keep ``MIS_TAKEOFF_ALT`` <= ``takeoff_altitude_m``),
ArduPilot the relative altitude from GUIDED. The env waits until the takeoff has finished (landed state
in air, altitude reached, the vehicle back in its hold mode), then streams the hold setpoint for
``offboard_prestream_s`` (PX4 accepts OFFBOARD only after more than a second of stream) and enters
OFFBOARD/GUIDED, asking again while the vehicle answers ``MAV_RESULT_TEMPORARILY_REJECTED``.

Episode end: a stop segment (every waypoint under ``stop_translation_m`` and ``stop_yaw_deg``),
``max_segments``, or any safety response. The next episode starts where the vehicle is (it never
flies back to a start) and only after ``go_ahead(index, message)`` returns True: no callback, no
flight. Instructions: :meth:`set_instruction` or ``set_options({"instruction": "..."})``.
A vehicle whose mode was taken over, or whose safety response cannot clear, is *parked*: its last
step returns ``done`` with the reason, and the next ``step`` raises :class:`VehicleParked`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from sb3_worldvln.envs.config import InterfaceConfig
from sb3_worldvln.envs.mavlink.camera import CameraError, OpenCVCamera
from sb3_worldvln.envs.mavlink.flight_log import FlightLog
from sb3_worldvln.envs.mavlink.geometry import (
    chain_waypoints,
    enu_to_ned,
    ned_to_enu,
    relative_state,
    scale_actions,
)
from sb3_worldvln.envs.mavlink.link import LinkConfig, MAVLinkLink
from sb3_worldvln.envs.mavlink.safety import SafetyConfig, clamp_segment
from sb3_worldvln.envs.mavlink.supervisor import SafetySupervisor
from sb3_worldvln.envs.spaces import action_space, observation_space
from sb3_worldvln.envs.text import tokenize

GoAhead = Callable[[int, str], bool]


class OperatorRequired(RuntimeError):
    """The env would fly, and no operator said go."""


class VehicleParked(RuntimeError):
    """A vehicle can no longer be flown by this env (take-over, safety stop, refused go-ahead)."""


@dataclass
class MAVLinkEnvConfig(InterfaceConfig):
    """Settings of a :class:`MAVLinkVecEnv`: the fields of
    :class:`~sb3_worldvln.envs.config.InterfaceConfig` (keyword-only; they must match the policy's
    training env) and these.

    :param connect: one URI per vehicle (see :mod:`.transport`).
    :param instruction: the instruction used until :meth:`MAVLinkVecEnv.set_instruction`.
    :param waypoint_tolerance_m, waypoint_tolerance_deg: a waypoint is reached within these.
    :param waypoint_timeout_s: extra time past the nominal flight time before moving on, seconds.
    :param takeoff_altitude_m: altitude of an env-commanded takeoff above home, metres (needs
        ``safety.allow_arming``; PX4 climbs to at least its ``MIS_TAKEOFF_ALT``).
    :param takeoff_timeout_s: how long the takeoff may take until it has finished, seconds.
    :param offboard_prestream_s: PX4: seconds of setpoint stream before asking for OFFBOARD (PX4 needs
        more than 1 s; the default leaves margin for link jitter). ArduPilot's GUIDED needs none.
    :param offboard_retries: further OFFBOARD/GUIDED requests while the vehicle answers
        ``MAV_RESULT_TEMPORARILY_REJECTED`` (0.5 s apart).
    :param signing_key: MAVLink 2 signing secret for every link, or None.
    :param connect_timeout_s: per vehicle.
    :param log_dir: flight logs root, or None for no log (do log real flights).
    :param safety: a :class:`~.safety.SafetyConfig`.
    """

    connect: Sequence[str] = ("udpin://127.0.0.1:14540",)
    instruction: str = ""
    waypoint_tolerance_m: float = 0.3
    waypoint_tolerance_deg: float = 10.0
    waypoint_timeout_s: float = 3.0
    takeoff_altitude_m: float = 2.5
    takeoff_timeout_s: float = 30.0
    offboard_prestream_s: float = 1.5
    offboard_retries: int = 3
    signing_key: str | bytes | None = None
    connect_timeout_s: float = 5.0
    log_dir: str | None = "flight_logs"
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self) -> None:
        if isinstance(self.connect, str):
            self.connect = (self.connect,)
        if not 1 <= len(self.connect) <= 64:
            raise ValueError(f"connect has {len(self.connect)} URIs; valid: 1 to 64")
        super().__post_init__()
        for name in ("waypoint_tolerance_m", "waypoint_tolerance_deg", "waypoint_timeout_s", "takeoff_altitude_m",
                     "takeoff_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be > 0")
        if not 0 <= self.offboard_prestream_s <= 10:
            raise ValueError(f"offboard_prestream_s={self.offboard_prestream_s} is out of range; valid: 0 to 10 "
                             "(PX4 needs more than 1)")
        if not 0 <= self.offboard_retries <= 10:
            raise ValueError(f"offboard_retries={self.offboard_retries} is out of range; valid: 0 to 10")
        if isinstance(self.safety, dict):
            self.safety = SafetyConfig(**self.safety)
        fence = self.safety.geofence
        if not fence.min_altitude_m < self.takeoff_altitude_m < fence.max_altitude_m:
            raise ValueError(f"takeoff_altitude_m={self.takeoff_altitude_m} must lie inside the geofence "
                             f"altitude band ({fence.min_altitude_m}, {fence.max_altitude_m})")


def check_finite(actions: np.ndarray) -> None:
    """:raises ValueError: naming the first (vehicle, waypoint, component) index that is NaN or infinite."""
    bad = np.argwhere(~np.isfinite(actions))
    if len(bad):
        index = tuple(int(i) for i in bad[0])
        raise ValueError(f"actions{list(index)} = {actions[index]}: every action must be finite (NaN and "
                         "infinity are refused; nothing was commanded)")


def plan_segment(action: np.ndarray, config: MAVLinkEnvConfig) -> tuple[np.ndarray, list[str], bool]:
    """One vehicle's finite ``(K, 4)`` action -> clamped body-frame steps, the clamps that acted, and
    whether it is a stop segment. Values outside [-1, 1] are clipped first."""
    c = config
    deltas = scale_actions(np.clip(action, -1.0, 1.0), c.step_m, c.step_yaw_deg)
    deltas, clamps = clamp_segment(deltas, c.safety)
    stop = bool((np.linalg.norm(deltas[:, :3], axis=1) < c.stop_translation_m).all()
                and (np.abs(deltas[:, 3]) < math.radians(c.stop_yaw_deg)).all())
    return deltas, clamps, stop


def waypoint_timeout(previous: np.ndarray, goal: np.ndarray, config: MAVLinkEnvConfig) -> float:
    """Seconds a vehicle may take from the waypoint ``previous`` to ``goal`` (both ``(x, y, z, yaw)`` in
    one frame, metres and radians) before the env moves on: the nominal flight time at the speed and yaw
    rate limits plus ``waypoint_timeout_s``."""
    s = config.safety
    return (float(np.linalg.norm(goal[:3] - previous[:3])) / s.max_speed_m_s
            + abs(math.remainder(goal[3] - previous[3], 2 * math.pi)) / math.radians(s.max_yaw_rate_deg_s)
            + config.waypoint_timeout_s)


def waypoint_reached(position: Sequence[float], yaw: float, goal: np.ndarray, config: MAVLinkEnvConfig) -> bool:
    """Whether ``position`` (x, y, z, metres) and ``yaw`` (radians) are within the waypoint tolerances of
    ``goal`` ``(x, y, z, yaw)``, all in one frame. Scalar maths, no array built: the offline flight calls
    it on every physics tick."""
    return (math.dist(position, goal[:3]) < config.waypoint_tolerance_m
            and abs(math.remainder(yaw - goal[3], 2 * math.pi)) < math.radians(config.waypoint_tolerance_deg))


class _Vehicle:
    """Everything about one vehicle: link, supervisor, camera, log and the episode's state."""

    def __init__(self, index: int, link: MAVLinkLink, supervisor: SafetySupervisor, camera,
                 log: FlightLog | None) -> None:
        self.index, self.link, self.supervisor, self.camera, self.log = index, link, supervisor, camera, log
        self.goal_enu = np.zeros(4)
        self.start_enu = np.zeros(4)
        self.history: list[np.ndarray] = []
        self.first_frame: np.ndarray | None = None
        self.segment = 0
        self.trajectory: list[np.ndarray] = []
        self.parked: str | None = None
        self.instruction = ""
        self.events_seen = 0

    def pose_enu(self) -> np.ndarray | None:
        s = self.link.state
        pose = s.pose_ned
        return ned_to_enu(pose) if np.isfinite(pose).all() else None


class MAVLinkVecEnv(VecEnv):
    """See the module docstring.

    :param config: a :class:`MAVLinkEnvConfig`.
    :param cameras: one per vehicle: an object with ``read() -> (frame, t)`` (and optional ``start``,
        ``close``), an OpenCV source (int device, path, URL), or a callable ``f(pose_fn) -> camera``
        (for :class:`~.camera.SimulatedCamera`, which renders at the vehicle's pose).
    :param go_ahead: ``go_ahead(vehicle_index, message) -> bool`` asked before every episode start;
        None refuses to fly.
    """

    def __init__(self, config: MAVLinkEnvConfig, cameras: Sequence[Any], go_ahead: GoAhead | None = None) -> None:
        self.config = c = config
        if len(cameras) != len(c.connect):
            raise ValueError(f"{len(cameras)} cameras for {len(c.connect)} vehicles; give one each")
        self.go_ahead = go_ahead
        super().__init__(len(c.connect), observation_space(c), action_space(c))
        self.vehicles: list[_Vehicle] = []
        self._actions: np.ndarray | None = None
        try:
            for i, uri in enumerate(c.connect):
                self.vehicles.append(self._open_vehicle(i, uri, cameras[i]))
        except BaseException:
            self.close()
            raise
        for v in self.vehicles:
            v.instruction = c.instruction

    def _open_vehicle(self, i: int, uri: str, camera_spec) -> _Vehicle:
        c, s = self.config, self.config.safety
        link = MAVLinkLink(LinkConfig(uri=uri, signing_key=c.signing_key, connect_timeout_s=c.connect_timeout_s,
                                      max_speed_m_s=s.max_speed_m_s, accel_m_s2=s.max_accel_m_s2,
                                      max_yaw_rate_deg_s=s.max_yaw_rate_deg_s))
        log = FlightLog(c.log_dir, vehicle=i) if c.log_dir is not None else None
        supervisor = SafetySupervisor(link, s, on_event=(lambda ev: log.record("safety", **ev)) if log else None)
        vehicle = _Vehicle(i, link, supervisor, None, log)
        if hasattr(camera_spec, "read"):
            camera = camera_spec
        elif callable(camera_spec):
            camera = camera_spec(vehicle.pose_enu)
        else:
            camera = OpenCVCamera(camera_spec, c.height, c.width)
        vehicle.camera = camera.start() if hasattr(camera, "start") else camera
        link.connect()  # after the camera: opening it may take seconds the link should not wait through
        return vehicle

    # ------------------------------------------------------------------ user API
    def set_instruction(self, text: str, indices: VecEnvIndices = None) -> None:
        """Use ``text`` from the next episode start on (for the given vehicles, default all)."""
        for i in self._get_indices(indices):
            self.vehicles[i].instruction = str(text)

    def emergency_stop(self, reason: str = "operator") -> None:
        """Every vehicle: hold position now, then the autopilot's Hold."""
        for v in self.vehicles:
            v.supervisor.emergency_stop(reason)

    @property
    def parked(self) -> list[str | None]:
        return [v.parked for v in self.vehicles]

    # ------------------------------------------------------------------ VecEnv
    def reset(self):
        for i, v in enumerate(self.vehicles):
            opts = self._options[i] or {}
            if "instruction" in opts:
                v.instruction = str(opts["instruction"])
            self.reset_infos[i] = self._start_episode(v)
        self._reset_options()
        return self._obs()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        c = self.config
        parked = [v for v in self.vehicles if v.parked]
        if parked:
            raise VehicleParked("; ".join(f"vehicle {v.index}: {v.parked}" for v in parked))
        actions = np.asarray(self._actions, dtype=np.float64) if self._actions is not None else None
        expected = (self.num_envs, c.segment_len, 4)
        if actions is None or actions.shape != expected:
            raise ValueError(f"actions must have shape {expected}, got "
                             f"{None if actions is None else actions.shape}")
        self._actions = None
        check_finite(actions)  # before clipping: np.clip turns +-inf into +-1, a full-scale step
        plans, stops = [], []
        for v, a in zip(self.vehicles, actions):
            deltas, clamps, stop = plan_segment(a, c)
            stops.append(stop)
            if v.log:
                v.log.record("action", segment=v.segment, action=a, deltas=deltas, clamps=clamps)
            plans.append(deltas)
        self._fly_segment(plans, stops)
        for v, stop in zip(self.vehicles, stops):
            v.segment += 0 if stop else 1
        obs = self._obs()
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict] = []
        for i, v in enumerate(self.vehicles):
            reason = self._end_reason(v, stops[i])
            info: dict = {"instruction": v.instruction, "safety_events": self._new_events(v)}
            if reason is not None:
                dones[i] = True
                info.update(end_reason=reason, trajectory=np.array(v.trajectory),
                            terminal_observation={k: val[i] for k, val in obs.items()})
                info["TimeLimit.truncated"] = reason == "max_segments"
                if v.log:
                    v.log.record("episode_end", reason=reason, segments=v.segment)
                try:
                    self.reset_infos[i] = self._start_episode(v)
                except (VehicleParked, OperatorRequired, RuntimeError) as e:
                    v.parked = str(e)
                    info["parked"] = v.parked
            infos.append(info)
        if dones.any():
            obs = self._obs()
        return obs, rewards, dones, infos

    def _end_reason(self, v: _Vehicle, stop: bool) -> str | None:
        if v.supervisor.override:
            return "mode_override"
        if v.supervisor.active:
            return ",".join(sorted(v.supervisor.reasons)) or "safety"
        if stop:
            return "stop"
        if v.segment >= self.config.max_segments:
            return "max_segments"
        return None

    def _new_events(self, v: _Vehicle) -> list[dict]:
        events = list(v.supervisor.events)
        new, v.events_seen = events[v.events_seen:], len(events)
        return new

    # ------------------------------------------------------------------ flying
    def _fly_segment(self, plans: list[np.ndarray], stops: list[bool]) -> None:
        c = self.config
        targets = []
        for v, deltas, stop in zip(self.vehicles, plans, stops):
            targets.append(None if stop or v.supervisor.active else chain_waypoints(v.goal_enu, deltas))
        for k in range(c.segment_len):
            waiting = []
            for v, t in zip(self.vehicles, targets):
                if t is None or v.supervisor.active:
                    continue
                ned = v.supervisor.guard(enu_to_ned(t[k]))
                if ned is None:
                    continue
                goal = ned_to_enu(ned)
                timeout = waypoint_timeout(v.goal_enu, goal, c)
                v.goal_enu = goal
                v.link.set_goal(ned)
                if v.log:
                    v.log.record("target", segment=v.segment, waypoint=k, target_ned=ned, target_enu=goal)
                waiting.append((v, time.monotonic() + timeout))
            self._wait_reached(waiting)
            for v, t in zip(self.vehicles, targets):
                if t is not None:
                    self._capture(v, k)

    def _wait_reached(self, waiting: list) -> None:
        while waiting:
            now = time.monotonic()
            still = []
            for v, deadline in waiting:
                pose = v.pose_enu()
                reached = pose is not None and waypoint_reached(pose[:3], pose[3], v.goal_enu, self.config)
                if not (reached or v.supervisor.active or now > deadline):
                    still.append((v, deadline))
            waiting = still
            if waiting:
                time.sleep(0.01)

    def _capture(self, v: _Vehicle, waypoint: int) -> None:
        try:
            frame, _ = v.camera.read()
        except CameraError as e:
            v.supervisor.emergency_stop(f"camera: {e}")
            frame = v.history[-1] if v.history else np.zeros((self.config.height, self.config.width, 3), np.uint8)
        v.history = (v.history + [frame])[-self.config.context_frames:]
        pose = v.pose_enu()
        if pose is not None:
            v.trajectory.append(pose)
        if v.log:
            v.log.frame(frame, v.segment, waypoint)
            s = v.link.state
            v.log.record("telemetry", segment=v.segment, waypoint=waypoint, position_ned=s.position,
                         velocity_ned=s.velocity, yaw_ned=s.yaw, mode=s.mode, armed=s.armed,
                         battery_pct=s.battery_pct)

    def _start_episode(self, v: _Vehicle) -> dict:
        c, sup, link = self.config, v.supervisor, v.link
        if sup.override:
            raise VehicleParked(f"the mode was taken over ({link.state.mode}); this env will not fly "
                                f"vehicle {v.index} again")
        if sup.active and not sup.clear():
            raise VehicleParked(f"safety response in force ({', '.join(sorted(sup.reasons))}); fix it and "
                                "create a new env")
        if self.go_ahead is None:
            raise OperatorRequired("starting an episode flies the vehicle: pass go_ahead=callable(index, "
                                   "message) -> bool to MAVLinkVecEnv")
        s = link.state
        airborne = s.armed and -s.position[2] > c.safety.geofence.min_altitude_m * 0.5
        message = (f"vehicle {v.index}: start episode with instruction {v.instruction!r}"
                   + ("" if airborne else f" (will arm and take off to {c.takeoff_altitude_m} m)"))
        if not self.go_ahead(v.index, message):
            raise VehicleParked(f"operator refused: {message}")
        if not airborne:
            self._take_off(v)
        if not (link.streaming and link.state.mode == "OFFBOARD"):
            sup.expect_mode("OFFBOARD")
            prestream = c.offboard_prestream_s if link.state.flavour == "px4" else 0.0
            link.enter_offboard(prestream, retries=c.offboard_retries)
            sup.engage("OFFBOARD")
        goal_ned = link.goal
        v.goal_enu = ned_to_enu(goal_ned)
        v.start_enu = v.pose_enu() if v.pose_enu() is not None else v.goal_enu.copy()
        v.segment, v.trajectory, v.history, v.first_frame = 0, [], [], None
        frame, _ = v.camera.read()
        v.first_frame = frame
        v.history = [frame] * c.context_frames
        v.trajectory.append(v.start_enu)
        v.events_seen = len(v.supervisor.events)
        if v.log:
            v.log.start_episode(instruction=v.instruction, start_enu=v.start_enu, uri=link.config.uri)
            v.log.frame(frame, 0, -1)
        return {"instruction": v.instruction}

    def _take_off(self, v: _Vehicle) -> None:
        c, link = self.config, v.link
        if not c.safety.allow_arming:
            raise OperatorRequired(f"vehicle {v.index} is on the ground or disarmed; arm and take off yourself, "
                                   "or set SafetyConfig(allow_arming=True)")
        px4 = link.state.flavour == "px4"
        if px4:
            # param7 is AMSL on PX4; param4-6 NaN: keep the current heading and position
            home = link.wait_for(lambda s: math.isfinite(s.home_altitude_amsl), c.connect_timeout_s,
                                 "the home altitude (HOME_POSITION or GLOBAL_POSITION_INT)").home_altitude_amsl
            params = (0, 0, 0, math.nan, math.nan, math.nan, home + c.takeoff_altitude_m)
            hold_mode = "HOLD"
        else:
            v.supervisor.expect_mode("OFFBOARD")
            link.set_mode("OFFBOARD")  # GUIDED: ArduCopter takes off only from there, to a relative altitude
            params = (0, 0, 0, 0, 0, 0, c.takeoff_altitude_m)
            hold_mode = "OFFBOARD"  # ArduCopter stays in GUIDED and holds there
        link.arm()
        link.command_ok(mavlink.MAV_CMD_NAV_TAKEOFF, params, what="takeoff")
        # streaming before the takeoff has finished would cut it short (ArduPilot) or race it (PX4)
        link.wait_for(lambda s: s.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR and s.mode == hold_mode
                      and -s.position[2] > c.takeoff_altitude_m - 0.3, c.takeoff_timeout_s,
                      f"the takeoff to {c.takeoff_altitude_m} m to finish (in air, back in {hold_mode})")

    def _obs(self) -> dict[str, np.ndarray]:
        c = self.config
        frames = np.zeros((self.num_envs, 1 + c.context_frames, c.height, c.width, 3), np.uint8)
        instr = np.zeros((self.num_envs, c.instruction_len), np.int64)
        state = np.zeros((self.num_envs, 6), np.float32)
        for i, v in enumerate(self.vehicles):
            if v.first_frame is not None:
                frames[i, 0] = v.first_frame
                frames[i, 1:] = np.stack(v.history[-c.context_frames:])
            instr[i] = tokenize(v.instruction, c.instruction_len, c.vocab_size, c.tokenizer)
            pose = v.pose_enu()
            state[i] = relative_state(pose if pose is not None else v.goal_enu, v.start_enu,
                                      v.segment / c.max_segments)
        return {"frames": frames, "instruction": instr, "state": state}

    def close(self) -> None:
        """Leave every vehicle in the autopilot's Hold (unless a pilot took over), then close."""
        for v in self.vehicles:
            try:
                if not v.supervisor.override and v.link.alive and v.link.state.armed:
                    v.supervisor.expect_mode("HOLD")
                    v.link.request_mode_nowait("HOLD")
                    time.sleep(0.05)
            finally:
                v.link.close()
                if v.camera is not None and hasattr(v.camera, "close"):
                    v.camera.close()
                if v.log:
                    v.log.close()

    # ------------------------------------------------------------------ VecEnv boilerplate
    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs):
        return [getattr(self, method_name)(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
