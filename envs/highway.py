"""Instruction-conditioned highway-env tasks: the WorldVLN observation and action conventions on a
third-party driving simulator.

* ``worldvln/HighwayInstruct-v0`` (:class:`HighwayInstructEnv`): "change to the left lane", "keep
  your lane", "overtake the car ahead", "slow down behind the car ahead", "take the exit".
* ``worldvln/ParkingInstruct-v0`` (:class:`ParkingInstructEnv`): "park in spot 3 of the top row".

Both wrap one highway-env env (``highway-fast-v0``, ``exit-v0`` or ``parking-v0`` classes with
``ContinuousAction``), drive its simulation directly (no highway-env observation or reward is computed
per step: they are pandas-based and cost more than the physics), render its top-down view with pygame
offscreen and resize it with OpenCV. highway_env and pygame are imported only when an env is built, so
importing this module (and registering the ids) stays cheap.
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_worldvln.envs.checks import check_action_values, check_reset_options
from sb3_worldvln.envs.spaces import instruction_space
from sb3_worldvln.envs.text import get_tokenizer

HIGHWAY_IDS: dict[str, str] = {
    "worldvln/HighwayInstruct-v0": "sb3_worldvln.envs.highway:HighwayInstructEnv",
    "worldvln/ParkingInstruct-v0": "sb3_worldvln.envs.highway:ParkingInstructEnv",
}
SPLITS = ("train", "val", "test")
STATE_DIM = 7
# Episode ids are drawn below this bound when reset() gets no episode_id.
NUM_TRAIN_EPISODES = 100_000


def register_highway_envs() -> None:
    """Register the highway ids with gymnasium (idempotent; imports nothing heavy)."""
    for env_id, entry_point in HIGHWAY_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry_point)


@dataclass
class DrivingConfig:
    """Settings shared by the driving tasks.

    :param height: H of the observed frames (px, >= 16).
    :param width: W of the observed frames (px, >= 16).
    :param render_scale: highway-env renders at ``render_scale`` times (H, W) before the OpenCV
        area resize (integer >= 1); 2 keeps thin lane markings visible at 64 x 64.
    :param segment_len: K, waypoints per action segment (>= 1); one waypoint = one highway-env
        policy step with ``ContinuousAction``.
    :param context_frames: recent frames kept after the first one (>= 1).
    :param instruction_len: L, token ids per instruction (>= 1).
    :param vocab_size: size of the hashed vocabulary (see :func:`~sb3_worldvln.envs.text.tokenize`).
    :param tokenizer: instruction tokenizer, ``"hashed"``, ``"glove"`` or ``"minilm"`` (:mod:`sb3_worldvln.envs.text`).
    :param max_segments: segments before the episode is truncated (>= 1).
    :param policy_frequency: waypoints per second (Hz, > 0).
    :param simulation_frequency: highway-env integration steps per second (Hz), a multiple of
        ``policy_frequency``.
    :param acceleration_range: action 1.0 on axis 0 is this acceleration (m/s^2, > 0).
    :param steering_range_deg: action 1.0 on axis 1 is this front-wheel angle (degrees, in (0, 60]).
    :param progress_weight: reward per metre of decrease of ``distance_to_goal`` (>= 0).
    :param time_cost: reward subtracted per segment (>= 0).
    :param success_bonus: reward added at the end of a successful episode (>= 0).
    :param collision_penalty: reward subtracted when the ego crashes or leaves the road (>= 0).
    """

    height: int = 64
    width: int = 64
    render_scale: int = 2
    segment_len: int = 8
    context_frames: int = 8
    instruction_len: int = 48
    vocab_size: int = 4096
    tokenizer: str = "hashed"
    max_segments: int = 10
    policy_frequency: float = 5.0
    simulation_frequency: float = 10.0
    acceleration_range: float = 5.0
    steering_range_deg: float = 6.0
    progress_weight: float = 0.2
    time_cost: float = 0.01
    success_bonus: float = 1.0
    collision_penalty: float = 1.0

    def __post_init__(self) -> None:
        for name, low in (("height", 16), ("width", 16), ("render_scale", 1), ("segment_len", 1),
                          ("context_frames", 1), ("instruction_len", 1), ("max_segments", 1)):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name}={value!r} must be an integer >= {low}")
        get_tokenizer(self.tokenizer, self.vocab_size)  # validates both
        if self.policy_frequency <= 0:
            raise ValueError(f"policy_frequency={self.policy_frequency!r} must be > 0 Hz")
        ratio = self.simulation_frequency / self.policy_frequency
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(
                f"simulation_frequency={self.simulation_frequency!r} must be a multiple (>= 1x) of "
                f"policy_frequency={self.policy_frequency!r}"
            )
        if self.acceleration_range <= 0:
            raise ValueError(f"acceleration_range={self.acceleration_range!r} must be > 0 m/s^2")
        if not 0 < self.steering_range_deg <= 60:
            raise ValueError(f"steering_range_deg={self.steering_range_deg!r} must lie in (0, 60]")
        for name in ("progress_weight", "time_cost", "success_bonus", "collision_penalty"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 0")

    @property
    def num_frames(self) -> int:
        return 1 + self.context_frames

    @property
    def steering_range(self) -> float:
        """Front-wheel angle of action 1.0 (rad)."""
        return float(np.deg2rad(self.steering_range_deg))


def episode_rng(task: str, split: str, episode_id: int, attempt: int = 0) -> np.random.Generator:
    """The generator of one episode: a pure function of (task, split, episode id, attempt)."""
    if split not in SPLITS:
        raise ValueError(f"split={split!r} is not one of {SPLITS}")
    if episode_id < 0:
        raise ValueError(f"episode_id={episode_id!r} must be >= 0")
    salt = sum(ord(c) * 31**i for i, c in enumerate(task)) % (2**31)
    return np.random.default_rng([salt, SPLITS.index(split), int(episode_id), int(attempt)])


def pick_phrase(phrases: tuple[str, ...], heldout: tuple[str, ...], instructions: str,
                rng: np.random.Generator) -> str:
    """The first (canonical) of ``phrases`` for ``"fixed"``, a random one of them for ``"open"`` (the
    train phrasings), a random one of ``heldout`` for ``"heldout"``.

    The held-out phrases share no verb or noun with the train ones, only function words, the lane
    sides "left" and "right", the object nouns ("car", "lane") and slot values (the drone grammar's
    protocol, :mod:`~sb3_worldvln.envs.instructions`; a test lists the shared words).
    """
    if instructions == "fixed":
        return phrases[0]
    if instructions in ("open", "heldout"):
        options = phrases if instructions == "open" else heldout
        return options[int(rng.integers(len(options)))]
    raise ValueError(f"instructions={instructions!r} must be 'fixed', 'open' or 'heldout' for the driving tasks")


class _DrivingEnv(gym.Env):
    """Shared machinery: inner highway-env env, frame history, segments of K waypoints, exact resets.

    Subclasses set :attr:`task` and implement ``_setup_episode``, ``_expert_segment``,
    ``_evaluate`` and ``_metrics``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}
    supports_exact_reset = True
    task: str = ""
    # Highway-env settings of the inner env, per subclass.
    inner_config: dict[str, Any] = {}

    def __init__(self, split: str = "train", instructions: str = "fixed", render_mode: str | None = None,
                 **config: Any) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is not supported; valid: None, 'rgb_array'")
        if split not in SPLITS:
            raise ValueError(f"split={split!r} is not one of {SPLITS}")
        pick_phrase(("",), ("",), instructions, np.random.default_rng(0))  # validates the value
        self.config = DrivingConfig(**config)
        self.tokenizer = get_tokenizer(self.config.tokenizer, self.config.vocab_size)
        self.split = split
        self.instructions = instructions
        self.render_mode = render_mode
        cfg = self.config
        self.observation_space = spaces.Dict({
            "frames": spaces.Box(0, 255, (cfg.num_frames, cfg.height, cfg.width, 3), np.uint8),
            "instruction": instruction_space(cfg),
            # Scaled positions and speeds stay within a few units; finite bounds keep checkers quiet.
            "state": spaces.Box(-1e4, 1e4, (STATE_DIM,), np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (cfg.segment_len, 2), np.float32)
        self._inners: dict[str, Any] = {}
        self.inner = None
        self._started = False

    # ------------------------------------------------------------------------------ inner env
    def _inner_env(self, kind: str):
        """The inner highway-env env of ``kind`` ("highway", "exit", "parking"), built once."""
        if kind not in self._inners:
            os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
            from highway_env.envs.exit_env import ExitEnv
            from highway_env.envs.highway_env import HighwayEnvFast
            from highway_env.envs.parking_env import ParkingEnv

            cls = {"highway": HighwayEnvFast, "exit": ExitEnv, "parking": ParkingEnv}[kind]
            cfg = self.config
            kind_config = dict(self.inner_config.get(kind, {}))
            # The view may be wider than the frames: the road is a long strip, so it is drawn at
            # aspect ``view_aspect`` and squeezed horizontally by the resize.
            aspect = kind_config.pop("view_aspect", 1.0)
            settings = {
                "action": {
                    "type": "ContinuousAction",
                    "acceleration_range": (-cfg.acceleration_range, cfg.acceleration_range),
                    "steering_range": (-cfg.steering_range, cfg.steering_range),
                    **self.inner_config.get("action", {}),
                },
                "observation": {"type": "Kinematics"},
                "policy_frequency": cfg.policy_frequency,
                "simulation_frequency": cfg.simulation_frequency,
                "screen_width": int(round(cfg.width * cfg.render_scale * aspect)),
                "screen_height": cfg.height * cfg.render_scale,
                "offscreen_rendering": True,
                # Our own time limit ends episodes; the inner one must never interfere.
                "duration": 1e9,
                **kind_config,
            }
            self._inners[kind] = cls(config=settings, render_mode="rgb_array")
        return self._inners[kind]

    def _render_inner(self) -> np.ndarray:
        """The inner env's top-down view resized to (H, W, 3) uint8."""
        inner = self.inner
        if inner.viewer is None:
            from highway_env.envs.common.graphics import EnvViewer

            # SDL's display init probes the display servers, and Wayland's prints "XDG_RUNTIME_DIR is
            # invalid" where there is none; the viewer draws on an offscreen Surface only, so SDL's dummy
            # driver is all it needs (a driver the user chose is kept).
            probe = "SDL_VIDEODRIVER" not in os.environ
            if probe:
                os.environ["SDL_VIDEODRIVER"] = "dummy"
            try:
                inner.viewer = EnvViewer(inner)
            finally:
                if probe:
                    del os.environ["SDL_VIDEODRIVER"]
            # SDL_VIDEODRIVER=dummy makes the viewer skip all drawing (black frames); offscreen
            # drawing on a plain Surface needs no display, so always draw.
            inner.viewer.enabled = True
            self._place_camera(inner.viewer)
        image = inner.render()
        # render() arms highway-env's auto-render, which would redraw every intermediate simulation
        # step of the next step: we render exactly once per waypoint ourselves.
        inner.enable_auto_render = False
        import cv2

        cfg = self.config
        return cv2.resize(image, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)

    def _place_camera(self, viewer) -> None:
        """Hook: fix the viewer's window (the default follows the ego)."""

    # ------------------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = check_reset_options(options, SPLITS)
        split = options.get("split", self.split)
        if "episode_id" in options:
            episode_id = int(options["episode_id"])
        else:
            episode_id = int(self.np_random.integers(NUM_TRAIN_EPISODES))
        instructions = options.get("instructions", self.instructions)
        self.episode_id, self.episode_split = episode_id, split
        attempt = 0
        while not self._setup_episode(episode_rng(self.task, split, episode_id, attempt), instructions):
            attempt += 1
            if attempt > 50:
                raise RuntimeError(f"no valid {self.task} episode for split={split!r} id={episode_id}")
        ego = self.inner.vehicle
        self.start_position = ego.position.copy()
        self.segment = 0
        self.time_s = 0.0
        self.crashed = self.offroad = False
        self.token_ids = self.tokenizer.encode(self.instruction_text, self.config.instruction_len)
        first = self._render_inner()
        self.first_frame = first
        self.recent = deque([first] * self.config.context_frames, maxlen=self.config.context_frames)
        self.trajectory = [self._pose()]
        self._started = True
        self._distance = self.distance_to_goal()
        return self._obs(), self._info(done=False)

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        action = check_action_values(action, self.action_space.shape, "K waypoints, acceleration/steering")
        inner = self.inner
        success = False
        terminated = False
        for k in range(self.config.segment_len):
            # Axis 1 is counter-clockwise (left) positive like the project's yaw; highway-env's
            # steering is positive towards +y, the right-hand lanes.
            inner.time += 1.0 / self.config.policy_frequency
            inner._simulate(np.array([action[k, 0], -action[k, 1]], dtype=np.float32))
            self.time_s += 1.0 / self.config.policy_frequency
            self.recent.append(self._render_inner())
            self.trajectory.append(self._pose())
            self._after_waypoint()
            ego = inner.vehicle
            self.crashed = self.crashed or bool(ego.crashed)
            self.offroad = self.offroad or (self.check_offroad and not ego.on_road)
            success, terminated = self._evaluate(final=False)
            if terminated or self.crashed or self.offroad:
                terminated = True
                break
        self.segment += 1
        truncated = not terminated and self.segment >= self.config.max_segments
        if truncated:
            success, _ = self._evaluate(final=True)
        success = success and not (self.crashed or self.offroad)
        distance = self.distance_to_goal()
        cfg = self.config
        reward = cfg.progress_weight * (self._distance - distance) - cfg.time_cost
        self._distance = distance
        if self.crashed or self.offroad:
            reward -= cfg.collision_penalty
        done = terminated or truncated
        if done:
            reward += cfg.success_bonus * float(success)
            self._started = False
        return self._obs(), float(reward), bool(terminated), bool(truncated), self._info(done, success)

    def render(self):
        if self.render_mode != "rgb_array" or self.inner is None:
            return None
        return self.inner.render()

    def close(self) -> None:
        for inner in self._inners.values():
            inner.close()
        self._inners.clear()
        self.inner = None

    # ------------------------------------------------------------------------------ helpers
    def _pose(self) -> np.ndarray:
        """(x, y, yaw) of the ego in the project frame: x along the road/lot, y left, yaw CCW."""
        ego = self.inner.vehicle
        return np.array([ego.position[0], -ego.position[1], -ego.heading], dtype=np.float64)

    def _state(self) -> np.ndarray:
        ego = self.inner.vehicle
        rel = ego.position - self.start_position
        vel = ego.velocity
        scale_m, scale_v = self.state_scales
        return np.array([
            rel[0] / scale_m, -rel[1] / scale_m, vel[0] / scale_v, -vel[1] / scale_v,
            np.cos(ego.heading), -np.sin(ego.heading), self.segment / self.config.max_segments,
        ], dtype=np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        frames = np.stack([self.first_frame, *self.recent])
        return {"frames": frames, "instruction": self.token_ids.copy(), "state": self._state()}

    def _info(self, done: bool, success: bool = False) -> dict[str, Any]:
        info: dict[str, Any] = {
            "episode_id": self.episode_id,
            "split": self.episode_split,
            "class_id": self.class_id,
            "instruction_text": self.instruction_text,
            "distance_to_goal": self._distance,
        }
        if not done:
            info["expert_action"] = self._expert_segment()
        else:
            info["success"] = info["is_success"] = bool(success)
            info["metrics"] = {
                "success": float(success),
                "position_error": self._distance,
                "collision": float(self.crashed),
                "offroad": float(self.offroad),
                "episode_time_s": self.time_s,
                **self._metrics(),
            }
            info["trajectory"] = np.array(self.trajectory, dtype=np.float32)
        return info

    def _to_action(self, acceleration: float, steering: float) -> np.ndarray:
        """highway-env controls (m/s^2, rad towards +y) -> one waypoint in action units."""
        return np.clip([acceleration / self.config.acceleration_range,
                        -steering / self.config.steering_range], -1.0, 1.0)

    def _ghost(self):
        """A copy of the ego kinematics that the road does not know (for expert look-ahead)."""
        from highway_env.vehicle.kinematics import Vehicle

        ego = self.inner.vehicle
        ghost = Vehicle(self.inner.road, ego.position.copy(), ego.heading, ego.speed)
        ghost.MIN_SPEED, ghost.MAX_SPEED = ego.MIN_SPEED, ego.MAX_SPEED
        return ghost

    def _advance_ghost(self, ghost, action: np.ndarray) -> None:
        """Integrate ``ghost`` over one waypoint exactly as the env integrates the ego."""
        cfg = self.config
        ghost.act({"acceleration": action[0] * cfg.acceleration_range, "steering": -action[1] * cfg.steering_range})
        substeps = int(round(cfg.simulation_frequency / cfg.policy_frequency))
        for _ in range(substeps):
            ghost.step(1.0 / cfg.simulation_frequency)

    def _after_waypoint(self) -> None:
        """Hook run after every waypoint (bookkeeping of per-episode conditions)."""

    # Subclass interface ---------------------------------------------------------------------
    state_scales: tuple[float, float] = (1.0, 1.0)
    # Leaving every lane ends the episode (highway); a parking lot's aisle is no lane.
    check_offroad: bool = True

    def _setup_episode(self, rng: np.random.Generator, instructions: str) -> bool:
        raise NotImplementedError

    def _expert_segment(self) -> np.ndarray:
        raise NotImplementedError

    def _evaluate(self, final: bool) -> tuple[bool, bool]:
        """(success, terminate now) after a waypoint; ``final`` at the time limit."""
        raise NotImplementedError

    def distance_to_goal(self) -> float:
        raise NotImplementedError

    def _metrics(self) -> dict[str, float]:
        return {}


def steering_to_lane(vehicle, lane, speed: float | None = None) -> float:
    """highway-env's lane-following steering (``ControlledVehicle.steering_control``) for a plain
    kinematic vehicle: lateral P-control -> heading reference -> heading P-control -> wheel angle.

    :param vehicle: a highway-env ``Vehicle`` (position (2,) m, heading rad, speed m/s).
    :param lane: the lane to follow (an ``AbstractLane``).
    :return: front-wheel angle (rad, positive towards +y).
    """
    from highway_env.vehicle.controller import ControlledVehicle as CV

    speed = max(abs(vehicle.speed if speed is None else speed), 1.0)
    s, lateral = lane.local_coordinates(vehicle.position)
    future_heading = lane.heading_at(s + speed * CV.TAU_PURSUIT)
    heading_command = np.arcsin(np.clip(-CV.KP_LATERAL * lateral / speed, -1, 1))
    heading_ref = future_heading + np.clip(heading_command, -np.pi / 4, np.pi / 4)
    heading_rate = CV.KP_HEADING * ((heading_ref - vehicle.heading + np.pi) % (2 * np.pi) - np.pi)
    slip = np.arcsin(np.clip(vehicle.LENGTH / 2 / speed * heading_rate, -1, 1))
    return float(np.clip(np.arctan(2 * np.tan(slip)), -CV.MAX_STEERING_ANGLE, CV.MAX_STEERING_ANGLE))


# ===================================================================================== highway
HIGHWAY_PHRASES: dict[str, tuple[str, ...]] = {
    "lane_left": ("Change to the left lane.", "Move over one lane to the left.",
                  "Switch into the lane on your left.", "Merge left by one lane."),
    "lane_right": ("Change to the right lane.", "Move over one lane to the right.",
                   "Switch into the lane on your right.", "Merge right by one lane."),
    "keep_lane": ("Keep your lane.", "Stay in this lane.", "Hold your current lane and keep driving.",
                  "Do not change lanes."),
    "overtake": ("Overtake the car ahead.", "Pass the car in front of you.",
                 "Get ahead of the vehicle in front.", "Overtake the vehicle ahead of you."),
    "follow": ("Slow down behind the car ahead.", "Follow the car in front at a safe distance.",
               "Stay behind the vehicle ahead.", "Drop back and follow the car ahead."),
    "exit": ("Take the exit.", "Take the next exit on the right.", "Leave the highway at the exit.",
             "Exit the highway."),
}
HIGHWAY_HELDOUT_PHRASES: dict[str, tuple[str, ...]] = {
    "lane_left": ("Shift a lane to the left.", "Steer across to the adjacent lane, left-hand side.",
                  "Occupy the neighbouring lane to the left."),
    "lane_right": ("Shift a lane to the right.", "Steer across to the adjacent lane, right-hand side.",
                   "Occupy the neighbouring lane to the right."),
    "keep_lane": ("Remain within the present lane.", "Continue without leaving the present lane.",
                  "Cruise on, sticking to the present lane."),
    "overtake": ("Pull out past the leading car.", "Accelerate beyond the leading car.", "Go by the leading car."),
    "follow": ("Trail the leading car, leaving a sensible gap.", "Tail the leading car with a sensible gap.",
               "Track the leading car from a sensible gap."),
    "exit": ("Turn off at the upcoming ramp.", "Quit the motorway via the off-ramp.", "Depart the road at the ramp."),
}
"""The held-out phrasings of each class (style ``"heldout"``, for evaluation only)."""
HIGHWAY_CLASSES = tuple(HIGHWAY_PHRASES)


class HighwayInstructEnv(_DrivingEnv):
    """Drive on a three-lane highway as a short instruction says, from top-down camera frames.

    ## Description
    Each episode is a highway-env traffic scene (``highway-fast-v0`` road and IDM traffic; for
    ``exit`` the ``exit-v0`` road, two through lanes, an exit lane at x = 400-500 m and the off-ramp)
    plus one instruction of a class drawn uniformly:

    Success rules (event classes are checked after every waypoint and end the episode at once; the
    others are judged at the time limit):

    * ``lane_left`` / ``lane_right``: on the adjacent lane on that side, lateral offset from its
      centre < ``lane_tol_m`` (0.5 m) and heading error < ``heading_tol_deg`` (3 deg).
    * ``keep_lane`` (at the end): never more than half a lane width (2 m) off the start lane's
      centre, heading error < 3 deg, speed >= ``min_speed`` (15 m/s).
    * ``overtake``: the ego's rear passes the front of the leader (the nearest car ahead on the
      start lane, within 35 m centre to centre at the start), in any lane.
    * ``follow`` (at the end): never alongside or ahead of the leader, bumper-to-bumper gap in
      [max(5 m, 0.5 s x ego speed), 40 m] and ego speed <= leader speed + 1 m/s.
    * ``exit``: on the exit lane or the off-ramp (highway-env's ``exit-v0`` success).

    Every rule also needs no collision and staying on the road; a collision or leaving the road ends
    the episode as a failure. The time limit is ``max_segments`` segments (default 10 x 8 waypoints x
    0.2 s = 16 s). Episodes of ``lane_left`` / ``lane_right`` start on a lane with a neighbour on that
    side; ``overtake`` / ``follow`` episodes have a leader.

    ## Action space
    ``Box(-1, 1, (K, 2), float32)``, K = ``segment_len`` (8). Row k is one 0.2 s waypoint:
    axis 0 acceleration x ``acceleration_range`` (5 m/s^2), axis 1 front-wheel angle x
    ``steering_range_deg`` (6 deg), positive = steer left (counter-clockwise, like the drone's yaw).
    Speed is limited to [0, 40] m/s.

    ## Observation space
    ``Dict``: ``frames`` Box(0, 255, (1 + context_frames, H, W, 3), uint8), the episode's first
    frame then the most recent ones (top-down view following the ego, 64 m x 32 m squeezed to
    H x W, ego at 30% from the left); ``instruction`` (L,) int64 hashed sub-word ids; ``state``
    (7,) float32 = x, y of the ego relative to its start (road frame, x along the road, y to the
    left, in units of 100 m), vx, vy (units of 30 m/s), cos and sin of the heading
    (counter-clockwise, road frame), segment index / max_segments.

    ## Rewards
    Per segment ``progress_weight`` (0.2 / m) x decrease of ``distance_to_goal`` - ``time_cost``
    (0.01), - ``collision_penalty`` (1) on a crash or off-road, + ``success_bonus`` (1) at a successful
    end. ``distance_to_goal`` (m): lane change / keep lane: lateral distance to the target lane's
    centre; overtake: how far the ego's rear is behind the leader's front (0 when passed); follow:
    distance of the gap from the allowed gap interval; exit: distance to the exit lane's centre at
    x = 450 m.

    ## Starting state
    ``reset(seed, options={"episode_id": i, "split": "train" | "val" | "test", "instructions":
    "fixed" | "open" | "heldout"})`` reproduces traffic, class and phrasing bit for bit: highway-env's RNG is
    seeded from (task, split, episode id). Without an ``episode_id`` one is drawn from ``seed``.

    ## Episode end
    Terminated on success (event classes), collision or leaving the road; truncated after
    ``max_segments``. The final ``info`` holds ``success`` / ``is_success``, ``metrics``, ``trajectory``
    ((N, 3) x, y, yaw); every ``info`` ``class_id``, ``instruction_text``, ``distance_to_goal``,
    ``episode_id``, ``split``; non-final ones ``expert_action`` (K, 2).

    ## Arguments
    ``HighwayInstructEnv(split="train", instructions="fixed", render_mode=None, classes=None,
    lane_tol_m=0.5, heading_tol_deg=3.0, min_speed=15.0, **config)``; ``classes`` restricts the
    instruction classes (a subset of :data:`HIGHWAY_CLASSES`), ``config`` are :class:`DrivingConfig`
    fields.
    """

    task = "highway"
    state_scales = (100.0, 30.0)
    inner_config = {
        "action": {"speed_range": (0.0, 40.0)},
        "highway": {"lanes_count": 3, "vehicles_count": 20, "scaling": 4.0, "centering_position": [0.3, 0.5],
                    "view_aspect": 2.0},
        "exit": {"lanes_count": 2, "vehicles_count": 10, "vehicles_density": 1.0, "scaling": 4.0,
                 "centering_position": [0.3, 0.5], "view_aspect": 2.0},
    }
    LEADER_RANGE_M = 35.0
    EXIT_X = (400.0, 500.0)

    def __init__(self, split: str = "train", instructions: str = "fixed", render_mode: str | None = None,
                 classes: tuple[str, ...] | list[str] | None = None, lane_tol_m: float = 0.5,
                 heading_tol_deg: float = 3.0, min_speed: float = 15.0, **config: Any) -> None:
        classes = tuple(classes) if classes is not None else HIGHWAY_CLASSES
        unknown = set(classes) - set(HIGHWAY_CLASSES)
        if not classes or unknown:
            raise ValueError(f"classes={classes!r} must be a non-empty subset of {HIGHWAY_CLASSES}")
        if lane_tol_m <= 0 or heading_tol_deg <= 0 or min_speed < 0:
            raise ValueError(f"lane_tol_m={lane_tol_m!r} and heading_tol_deg={heading_tol_deg!r} must be > 0, "
                             f"min_speed={min_speed!r} >= 0")
        self.classes = classes
        self.lane_tol_m = float(lane_tol_m)
        self.heading_tol = float(np.deg2rad(heading_tol_deg))
        self.min_speed = float(min_speed)
        super().__init__(split, instructions, render_mode, **config)

    # ------------------------------------------------------------------------------ episode
    def _setup_episode(self, rng: np.random.Generator, instructions: str) -> bool:
        class_id = self.classes[int(rng.integers(len(self.classes)))]
        self.inner = self._inner_env("exit" if class_id == "exit" else "highway")
        self.inner.reset(seed=int(rng.integers(2**31)))
        ego = self.inner.vehicle
        _from, _to, lane_id = ego.lane_index
        n_lanes = len(self.inner.road.network.graph[_from][_to])
        self.leader = self._leader()
        if class_id == "lane_left" and lane_id == 0 or class_id == "lane_right" and lane_id == n_lanes - 1:
            return False
        if class_id in ("overtake", "follow") and self.leader is None:
            return False
        self.class_id = class_id
        self.start_lane = ego.lane_index
        offset = {"lane_left": -1, "lane_right": 1}.get(class_id, 0)
        self.target_lane = (_from, _to, lane_id + offset)
        self.instruction_text = pick_phrase(HIGHWAY_PHRASES[class_id], HIGHWAY_HELDOUT_PHRASES[class_id], instructions,
                                            rng)
        self.kept_lane = True
        self.stayed_behind = True
        return True

    def _leader(self):
        """The nearest vehicle ahead on the ego's lane within LEADER_RANGE_M (centre to centre)."""
        ego = self.inner.vehicle
        lane = self.inner.road.network.get_lane(ego.lane_index)
        s_ego = lane.local_coordinates(ego.position)[0]
        best, best_s = None, np.inf
        for v in self.inner.road.vehicles:
            if v is ego or v.lane_index != ego.lane_index:
                continue
            ds = lane.local_coordinates(v.position)[0] - s_ego
            if 0 < ds <= self.LEADER_RANGE_M and ds < best_s:
                best, best_s = v, ds
        return best

    # ------------------------------------------------------------------------------ rules
    def _lane_error(self, lane_index) -> tuple[float, float]:
        """(|lateral offset| m, |heading error| rad) of the ego w.r.t. a lane."""
        ego = self.inner.vehicle
        lane = self.inner.road.network.get_lane(lane_index)
        s, lateral = lane.local_coordinates(ego.position)
        heading_error = (ego.heading - lane.heading_at(s) + np.pi) % (2 * np.pi) - np.pi
        return abs(float(lateral)), abs(float(heading_error))

    def _gap(self) -> float:
        """Bumper-to-bumper gap to the leader along the road (m; negative once alongside/ahead)."""
        ego, lead = self.inner.vehicle, self.leader
        return float(lead.position[0] - ego.position[0] - (lead.LENGTH + ego.LENGTH) / 2)

    def _gap_window(self) -> tuple[float, float]:
        return max(5.0, 0.5 * self.inner.vehicle.speed), 40.0

    def _on_exit(self) -> bool:
        ego = self.inner.vehicle
        n = self.inner.config["lanes_count"]
        return ego.lane_index in (("1", "2", n), ("2", "exit", 0))

    def _after_waypoint(self) -> None:
        if self.class_id == "keep_lane":
            lateral, _ = self._lane_error(self.start_lane)
            self.kept_lane = self.kept_lane and lateral < 2.0
        elif self.class_id == "follow":
            self.stayed_behind = self.stayed_behind and self._gap() > 0

    def _evaluate(self, final: bool) -> tuple[bool, bool]:
        c = self.class_id
        if c in ("lane_left", "lane_right"):
            lateral, heading = self._lane_error(self.target_lane)
            ok = self.inner.vehicle.lane_index == self.target_lane and lateral < self.lane_tol_m \
                and heading < self.heading_tol
            return ok, ok
        if c == "overtake":
            ego, lead = self.inner.vehicle, self.leader
            ok = ego.position[0] - ego.LENGTH / 2 >= lead.position[0] + lead.LENGTH / 2
            return bool(ok), bool(ok)
        if c == "exit":
            ok = self._on_exit()
            return ok, ok
        if not final:
            return False, False
        if c == "keep_lane":
            lateral, heading = self._lane_error(self.start_lane)
            ok = self.kept_lane and heading < self.heading_tol and self.inner.vehicle.speed >= self.min_speed
            return bool(ok), False
        low, high = self._gap_window()
        gap = self._gap()
        ok = self.stayed_behind and low <= gap <= high and self.inner.vehicle.speed <= self.leader.speed + 1.0
        return bool(ok), False

    def distance_to_goal(self) -> float:
        c = self.class_id
        if c in ("lane_left", "lane_right", "keep_lane"):
            return self._lane_error(self.target_lane)[0]
        if c == "overtake":
            ego, lead = self.inner.vehicle, self.leader
            return float(max(0.0, lead.position[0] + lead.LENGTH / 2 - (ego.position[0] - ego.LENGTH / 2)))
        if c == "follow":
            low, high = self._gap_window()
            gap = self._gap()
            return float(max(low - gap, gap - high, 0.0))
        n = self.inner.config["lanes_count"]
        exit_lane = self.inner.road.network.get_lane(("1", "2", n))
        goal = exit_lane.position(exit_lane.length / 2, 0)
        if self._on_exit():
            return 0.0
        return float(np.linalg.norm(self.inner.vehicle.position - goal))

    def _metrics(self) -> dict[str, float]:
        lateral, heading = self._lane_error(self.inner.vehicle.lane_index)
        return {"lane_offset_m": lateral, "heading_error_deg": float(np.rad2deg(heading)),
                "speed": float(self.inner.vehicle.speed)}

    # ------------------------------------------------------------------------------ expert
    def _expert_lane(self, ghost, t: float):
        """The lane the expert steers to from the ghost's position (a lane change only into a free gap)."""
        road, c = self.inner.road, self.class_id
        if c in ("lane_left", "lane_right", "keep_lane", "follow"):
            return self.target_lane
        current = ghost.lane_index
        _from, _to, lane_id = current
        n_lanes = len(road.network.graph[_from][_to])
        if c == "overtake":
            if self.start_lane[:2] != (_from, _to) or self.leader_passed(ghost, t):
                return current
            if getattr(ghost, "expert_lane", None) not in (None, self.start_lane):
                return ghost.expert_lane
            # Pass on the left where that lane is free, as traffic rules prefer, else on the right.
            start = self.start_lane[2]
            for side in (start - 1, start + 1):
                wanted = (_from, _to, side)
                if 0 <= side < n_lanes and self._lane_is_free(ghost, wanted, t):
                    ghost.expert_lane = wanted
                    return wanted
            return current
        elif (_from, _to) == ("2", "exit"):
            return current
        else:  # exit: keep moving right; the exit lane exists only on the segment "1" -> "2".
            wanted = (_from, _to, min(lane_id + 1, n_lanes - 1))
        if wanted == current or wanted == getattr(ghost, "expert_lane", None) or self._lane_is_free(ghost, wanted, t):
            ghost.expert_lane = wanted
            return wanted
        return current

    def leader_passed(self, ghost, t: float) -> bool:
        lead = self.leader
        return bool(ghost.position[0] - ghost.LENGTH / 2 >= lead.position[0] + lead.velocity[0] * t + lead.LENGTH / 2)

    def _lane_is_free(self, ghost, lane_index, t: float) -> bool:
        """No vehicle (at constant speed) within a safe gap ahead of or behind the ghost on ``lane_index``."""
        lane = self.inner.road.network.get_lane(lane_index)
        s_ghost = lane.local_coordinates(ghost.position)[0]
        for v in self.inner.road.vehicles:
            if v is self.inner.vehicle or v.lane_index[:2] != lane_index[:2]:
                continue
            if v.lane_index != lane_index and getattr(v, "target_lane_index", None) != lane_index:
                continue
            ds = lane.local_coordinates(v.position + v.velocity * t)[0] - s_ghost
            front_gap = ds - v.LENGTH
            rear_gap = -ds - v.LENGTH
            if ds >= 0 and front_gap < max(6.0, 0.5 * ghost.speed + 2.0 * (ghost.speed - v.speed)):
                return False
            if ds < 0 and rear_gap < max(6.0, 6.0 + 2.0 * (v.speed - ghost.speed)):
                return False
        return True

    def _front_vehicle(self, ghost, lane_index, t: float):
        """(gap m, speed m/s) of the nearest vehicle ahead of the ghost on ``lane_index`` at time t,
        others predicted at constant speed; (inf, 0) when there is none."""
        lane = self.inner.road.network.get_lane(lane_index)
        s_ghost = lane.local_coordinates(ghost.position)[0]
        best = (np.inf, 0.0)
        for v in self.inner.road.vehicles:
            if v is self.inner.vehicle or v.lane_index[:2] != lane_index[:2]:
                continue
            if v.lane_index != lane_index and v.target_lane_index != lane_index:
                continue
            s = lane.local_coordinates(v.position + v.velocity * t)[0] - s_ghost - v.LENGTH
            if -v.LENGTH < s < best[0]:
                best = (s, v.speed)
        return best

    def _expert_segment(self) -> np.ndarray:
        """K waypoints of highway-env's lane-following steering and a gap-keeping speed control,
        planned on a ghost copy of the ego with the other vehicles at constant speed."""
        from highway_env.vehicle.controller import ControlledVehicle as CV

        cfg = self.config
        ghost = self._ghost()
        road = self.inner.road
        dt = 1.0 / cfg.policy_frequency
        out = np.zeros(self.action_space.shape, dtype=np.float32)
        for k in range(cfg.segment_len):
            t = k * dt
            lane_index = self._expert_lane(ghost, t)
            steering = steering_to_lane(ghost, road.network.get_lane(lane_index))
            if self.class_id == "follow" and self.leader is not None:
                lead_pos = self.leader.position + self.leader.velocity * t
                gap = lead_pos[0] - ghost.position[0] - (self.leader.LENGTH + ghost.LENGTH) / 2
                desired = max(8.0, 1.0 * self.leader.speed) + 5.0
                accel = 0.4 * (gap - desired) + 1.2 * (self.leader.speed - 1.5 - ghost.speed)
            else:
                target_speed = {"overtake": 35.0, "exit": 22.0}.get(self.class_id, 25.0)
                accel = CV.KP_A * (target_speed - ghost.speed)
                gap, speed = self._front_vehicle(ghost, lane_index, t)
                current = ghost.lane_index if ghost.lane_index[:2] == lane_index[:2] else lane_index
                if current != lane_index:
                    g2, s2 = self._front_vehicle(ghost, current, t)
                    if g2 < gap:
                        gap, speed = g2, s2
                desired = 5.0 + 1.2 * ghost.speed
                if gap < desired + 10.0:
                    accel = min(accel, 0.5 * (gap - desired) + 1.0 * (speed - ghost.speed))
            out[k] = self._to_action(accel, steering)
            self._advance_ghost(ghost, out[k])
        return out


# ===================================================================================== parking
PARKING_PHRASES = (
    "Park in spot {n} of the {row} row.",
    "Park the car in the {row} row, spot {n}.",
    "Pull into parking space {n} in the {row} row.",
    "Find spot number {n} on the {row} row and park there.",
    "Go to the {row} row and park in space {n}.",
)
PARKING_HELDOUT_PHRASES = (
    "Leave the vehicle inside bay {n} on the {row} side.",
    "Stop inside bay {n}, {row} side.",
    "Settle the vehicle inside bay {n} of the {row} side.",
)
"""Held-out phrasings of the spot (style ``"heldout"``, for evaluation only)."""
NUM_SPOTS = 14


class ParkingInstructEnv(_DrivingEnv):
    """Park in the spot an instruction names ("Park in spot 3 of the top row."), from frames.

    ## Description
    highway-env's ``parking-v0`` lot: two rows of 14 spots (4 m wide, 8 m deep) across a 20 m aisle,
    walls around; the car starts at the centre with a random heading. The instruction names a spot:
    row ``top`` (the row drawn at the top of the frames, highway-env lanes ``("b", "c", i)``, y < 0 in
    highway-env, y > 0 in the project frame) or ``bottom`` (``("a", "b", i)``), spot N = 1..14
    counted left to right as drawn. That spot becomes ``parking-v0``'s goal.

    ## Success
    highway-env's own rule: the weighted L1 distance between ego and goal features (x, y / 100 m,
    vx, vy / 5 m/s, cos h, sin h; weights 1, 0.3, 0, 0, 0.02, 0.02) below 0.12^2 = 0.0144, i.e.
    within about 1.4 m (x) or 4.8 m (y, along the spot), nose in either way only if the heading is
    within ~20 degrees. Terminates with success; a collision (walls included) ends it as failure;
    truncated after ``max_segments`` (default 10 x 8 x 0.2 s = 16 s).

    ## Action space
    ``Box(-1, 1, (K, 2), float32)``: acceleration x 5 m/s^2 (negative brakes, then reverses), front
    wheel angle x ``steering_range_deg`` (default 45 here), positive = left.

    ## Observation space
    As :class:`HighwayInstructEnv`, the frames show the whole lot (fixed camera, 71 m x 44 m
    squeezed to H x W); ``state`` positions in units of 20 m, speeds of 5 m/s.

    ## Rewards and info
    As :class:`HighwayInstructEnv` with ``distance_to_goal`` = distance to the spot centre (m);
    ``class_id`` is ``"park_top"`` or ``"park_bottom"``; ``expert_action`` comes from a pure-pursuit
    planner (down the aisle's centre line to the spot's column, then straight in).
    """

    task = "parking"
    state_scales = (20.0, 5.0)
    check_offroad = False
    inner_config = {"parking": {"scaling": 2.9, "centering_position": [0.5, 0.5], "vehicles_count": 0,
                                "view_aspect": 1.6}}

    def __init__(self, split: str = "train", instructions: str = "fixed", render_mode: str | None = None,
                 **config: Any) -> None:
        config.setdefault("steering_range_deg", 45.0)
        super().__init__(split, instructions, render_mode, **config)

    def _place_camera(self, viewer) -> None:
        class _Fixed:
            position = np.zeros(2)

        viewer.observer_vehicle = _Fixed()

    def _setup_episode(self, rng: np.random.Generator, instructions: str) -> bool:
        row = ("top", "bottom")[int(rng.integers(2))]
        spot = int(rng.integers(NUM_SPOTS)) + 1
        self.inner = self._inner_env("parking")
        self.inner.reset(seed=int(rng.integers(2**31)))
        self.set_goal(row, spot)
        self.class_id = f"park_{row}"
        template = pick_phrase(PARKING_PHRASES, PARKING_HELDOUT_PHRASES, instructions, rng)
        self.instruction_text = template.format(n=spot, row=row)
        return True

    def set_goal(self, row: str, spot: int) -> None:
        """Make spot ``spot`` (1..14, left to right) of ``row`` ("top" / "bottom") the goal."""
        if row not in ("top", "bottom") or not 1 <= spot <= NUM_SPOTS:
            raise ValueError(f"row={row!r} must be 'top' or 'bottom' and spot={spot!r} in [1, {NUM_SPOTS}]")
        lane_index = ("b", "c", spot - 1) if row == "top" else ("a", "b", spot - 1)
        lane = self.inner.road.network.get_lane(lane_index)
        goal = self.inner.vehicle.goal
        goal.position = lane.position(lane.length / 2, 0)
        goal.heading = lane.heading
        self.row, self.spot, self.goal_lane = row, spot, lane_index

    def _features(self, obj) -> np.ndarray:
        """parking-v0's KinematicsGoal features (x, y, vx, vy, cos h, sin h), scaled 100, 100, 5, 5."""
        return np.array([obj.position[0] / 100, obj.position[1] / 100, obj.velocity[0] / 5, obj.velocity[1] / 5,
                         np.cos(obj.heading), np.sin(obj.heading)])

    def _evaluate(self, final: bool) -> tuple[bool, bool]:
        ego = self.inner.vehicle
        ok = bool(self.inner._is_success(self._features(ego), self._features(ego.goal)))
        return ok, ok

    def distance_to_goal(self) -> float:
        ego = self.inner.vehicle
        return float(np.linalg.norm(ego.position - ego.goal.position))

    def _metrics(self) -> dict[str, float]:
        ego = self.inner.vehicle
        err = (ego.heading - ego.goal.heading + np.pi) % (2 * np.pi) - np.pi
        return {"heading_error_deg": float(np.rad2deg(abs(err))), "speed": float(ego.speed)}

    def _expert_segment(self) -> np.ndarray:
        """Pure pursuit (5 m look-ahead) along a path down the aisle's centre line to the spot's
        column, then straight into the spot; at most 4 m/s, slowing to stop at the spot centre."""
        cfg = self.config
        ghost = self._ghost()
        goal = self.inner.vehicle.goal
        path = np.array([[self.start_position[0], 0.0], [goal.position[0], 0.0], goal.position])
        seg = np.diff(path, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        starts = np.concatenate([[0.0], np.cumsum(seg_len)])
        total = starts[-1]
        out = np.zeros(self.action_space.shape, dtype=np.float32)
        for k in range(cfg.segment_len):
            s_near, d_near = 0.0, np.inf
            for i in range(2):
                if seg_len[i] < 1e-6:
                    continue
                u = np.clip((ghost.position - path[i]) @ seg[i] / seg_len[i] ** 2, 0.0, 1.0)
                d = np.linalg.norm(path[i] + u * seg[i] - ghost.position)
                if d < d_near:
                    s_near, d_near = starts[i] + u * seg_len[i], d
            s_target = min(s_near + 5.0, total)
            i = min(int(np.searchsorted(starts, s_target, side="right")) - 1, 1)
            target = path[i] + (s_target - starts[i]) / max(seg_len[i], 1e-6) * seg[i]
            to_target = target - ghost.position
            alpha = (np.arctan2(to_target[1], to_target[0]) - ghost.heading + np.pi) % (2 * np.pi) - np.pi
            curvature = 2.0 * np.sin(alpha) / max(np.linalg.norm(to_target), 1.0)
            # highway-env's bicycle: heading rate = v sin(beta) / (L / 2), beta = atan(tan(delta) / 2).
            beta = np.arcsin(np.clip(curvature * ghost.LENGTH / 2, -1.0, 1.0))
            steering = float(np.arctan(2.0 * np.tan(beta)))
            remaining = total - s_near + d_near
            target_speed = min(4.0, 0.8 * remaining) if abs(alpha) < np.pi / 2 else 2.0
            accel = 2.0 * (target_speed - ghost.speed)
            out[k] = self._to_action(accel, steering)
            self._advance_ghost(ghost, out[k])
        return out


# Importing the module registers the ids, so "sb3_worldvln.envs.highway:worldvln/HighwayInstruct-v0"
# works in gym.make and in SubprocVecEnv workers, which do not inherit the parent's registry.
register_highway_envs()
