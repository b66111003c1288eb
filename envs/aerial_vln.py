"""``AerialVLNEnv``: one aerial vision-language navigation episode as a gymnasium env."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sb3_worldvln.envs.config import EnvConfig
from sb3_worldvln.envs.core import SimulatorCore
from sb3_worldvln.envs.spaces import action_space, observation_space
from sb3_worldvln.envs.topdown import render_overview


class AerialVLNEnv(gym.Env):
    """Fly a drone where a natural-language instruction says, from egocentric camera frames.

    ## Description
    Each episode is one navigation case of a task suite: a procedural scene, a start pose, a goal and
    an instruction ("Fly to the left side of the red car."). The policy decides a *segment* of K
    body-frame waypoints at a time; the env executes them, renders one frame per waypoint and slides
    them into the frame history. ``worldvln/UAVFlow-v0`` is the outdoor suite with the ten UAV-Flow
    classes; ``worldvln/IndoorUAV-v0`` the indoor suite of 1-3 composed motions (Easy / Medium / Hard).

    ## Action space
    ``Box(-1, 1, (K, 4), float32)``, K = ``segment_len`` (default 8). Row k is waypoint k:

    | index | meaning | scale (default) |
    |-------|---------|-----------------|
    | 0 | dx, forward, body frame | ``step_m`` = 0.5 m |
    | 1 | dy, left, body frame | ``step_m`` |
    | 2 | dz, up | ``step_m`` |
    | 3 | dyaw, counter-clockwise | ``step_yaw_deg`` = 15 degrees |

    Each waypoint translates at the current heading, then turns. Values outside [-1, 1] are clipped;
    NaN, inf or a wrong shape raise ``ValueError`` and change nothing.

    ## Observation space
    ``Dict``:

    | key | space | content |
    |-----|-------|---------|
    | ``frames`` | Box(0, 255, (1 + context_frames, H, W, 3), uint8) | first frame of the episode, then the most recent frames, oldest first (padded with the first frame at the start) |
    | ``instruction`` | Box(0, vocab_size - 1, (L,), int64) | hashed sub-word ids, numbers digit by digit, 0 = padding |
    | ``state`` | Box(-1e4, 1e4, (6,), float32) | x, y, z relative to the start in the start heading's frame (m); sin, cos of yaw relative to start; segment index / max_segments |

    ## Rewards
    Per segment: ``progress_weight`` (0.2 / m) times the decrease of the distance to the goal, plus
    ``yaw_progress_weight`` (0.3 / rad) times the decrease of the yaw error, minus ``time_cost``
    (0.01); at the end of the episode ``success_bonus`` (1.0) if the success rule holds. Following
    the oracle earns about ``0.2 * distance + 0.3 * yaw change + 1``.

    ## Starting state
    ``reset(seed=s, options={"episode_id": i, "split": "train" | "val" | "test", "instructions":
    "fixed" | "open" | "heldout" | "mixed" | PATH})`` reproduces scene, start pose and instruction
    exactly (``"open"``: the train phrasings; ``"heldout"``: the held-out ones, for evaluation; see
    :mod:`~sb3_worldvln.envs.instructions`). Without an ``episode_id`` a train episode id is drawn from
    the env's RNG (seeded by ``seed``).

    ## Episode end
    Terminated when a segment's every waypoint moves less than 3 cm and 1 degree (the benchmarks'
    stop); truncated after ``max_segments`` (20) segments. The final ``info`` holds ``success``,
    ``metrics`` (position_error, yaw_error_deg, success, success_1m, ne, ndtw, sdtw ...),
    ``trajectory`` and ``reference`` ((N, 4) poses in the start frame) and the class
    (``class_id``) or ``difficulty``. Every ``info`` holds ``expert_action``: the oracle's segment
    from the current pose, in action units.

    ## Arguments
    ``AerialVLNEnv(suite="uavflow", split="train", instructions="fixed", render_mode=None,
    **config)`` where ``config`` are fields of :class:`~sb3_worldvln.envs.config.EnvConfig`
    (``height``, ``width``, ``segment_len``, ``context_frames``, ``max_segments``, ...).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}
    supports_exact_reset = True

    def __init__(self, suite: str = "uavflow", split: str = "train", instructions: str = "fixed",
                 render_mode: str | None = None, **config: Any) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is not supported; valid: None, 'rgb_array'")
        self.config = EnvConfig.from_kwargs(suite=suite, **config)
        self.core = SimulatorCore(self.config, 1, split=split, instructions=instructions)
        self.observation_space = observation_space(self.config)
        self.action_space = action_space(self.config)
        self.render_mode = render_mode
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        info = self.core.reset_slots([0], [self.np_random], [options])[0]
        self._started = True
        return self._obs(), info

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        actions = self.core.check_actions(np.asarray(action)[None])
        rewards, terminated, truncated, infos = self.core.step(actions)
        if terminated[0] or truncated[0]:
            self._started = False
        return self._obs(), float(rewards[0]), bool(terminated[0]), bool(truncated[0]), infos[0]

    def render(self):
        if self.render_mode != "rgb_array" or self.core.slots[0] is None:
            return None
        return render_overview(self.core, 0)

    def _obs(self) -> dict[str, np.ndarray]:
        return {k: v[0] for k, v in self.core.observations([0]).items()}

    @property
    def instructions(self) -> str:
        """The default instruction source of resets that name none."""
        return self.core.default_instructions

    @property
    def episode(self):
        """The current :class:`~sb3_worldvln.envs.tasks.Episode`."""
        return self.core.slots[0].episode if self.core.slots[0] is not None else None
