"""A complete custom env for ``WorldVLNPolicy`` and exact GRPO groups (the example of docs/custom_env.md).

A point flies over a 4 m x 4 m floor on which a red and a blue square lie; the instruction names one
("fly to the red square") and the episode succeeds when the point is within 0.5 m of it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_worldvln.envs.text import tokenize

SPLITS = ("train", "val", "test")
COLOURS = {"red": (220, 40, 40), "blue": (40, 80, 220)}
ARENA_M = 4.0  # side of the square floor, metres; the start is its centre
STEP_M = 0.25  # metres per waypoint at action 1.0
SUCCESS_M = 0.5
INSTRUCTION_LEN, VOCAB_SIZE = 16, 4096


class ColourGoalEnv(gym.Env):
    """Fly to the named coloured square.

    * Action: ``Box(-1, 1, (K, 2))``, K waypoints of (dx, dy), ``STEP_M`` metres per unit each.
    * Observation (the keys ``WorldVLNPolicy`` reads):

      | key | space | meaning |
      |---|---|---|
      | ``frames`` | ``Box(0, 255, (1 + context_frames, H, W, 3), uint8)`` | first frame, then the newest ones |
      | ``instruction`` | ``Box(0, VOCAB_SIZE - 1, (INSTRUCTION_LEN,), int64)`` | token ids, 0 = padding |
      | ``state`` | ``Box(-10, 10, (3,), float32)`` | x, y from the start (m), segment / max_segments |

    * Episode: ends with success within ``SUCCESS_M`` of the named square (``terminated``), or after
      ``max_segments`` segments (``truncated``).
    * Reward: metres of progress towards the goal per segment, + 1 on success.
    * Info: every step ``expert_action`` (K, 2) for the state of the returned observation (the reset
      info too) and ``distance_to_goal`` (m); at the end ``success``, ``is_success``, ``metrics``
      (``position_error``) and ``class_id`` (the colour).
    * Exact reset: ``reset(options={"episode_id": i, "split": s})`` rebuilds episode i of split s bit
      for bit, so the env declares ``supports_exact_reset = True``.
    """

    metadata: dict[str, Any] = {"render_modes": []}
    supports_exact_reset = True

    def __init__(self, size: int = 16, segment_len: int = 4, context_frames: int = 4, max_segments: int = 6):
        self.size, self.segment_len = size, segment_len
        self.context_frames, self.max_segments = context_frames, max_segments
        self.action_space = spaces.Box(-1.0, 1.0, (segment_len, 2), np.float32)
        self.observation_space = spaces.Dict({
            "frames": spaces.Box(0, 255, (1 + context_frames, size, size, 3), np.uint8),
            "instruction": spaces.Box(0, VOCAB_SIZE - 1, (INSTRUCTION_LEN,), np.int64),
            "state": spaces.Box(-10.0, 10.0, (3,), np.float32),
        })

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"episode_id", "split"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; valid: episode_id, split")
        split = options.get("split", "train")
        if split not in SPLITS:
            raise ValueError(f"split={split!r} is not valid; choose one of {SPLITS}")
        episode_id = options.get("episode_id")
        if episode_id is None:  # a fresh episode from the env's seeded RNG
            rng = self.np_random
        elif isinstance(episode_id, (int, np.integer)) and episode_id >= 0:
            rng = np.random.default_rng([int(episode_id), SPLITS.index(split)])
        else:
            raise ValueError(f"episode_id={episode_id!r} is not valid; expected an integer >= 0")
        angles = rng.uniform(-np.pi, np.pi) + np.array([0.0, np.pi])  # the squares on opposite sides
        self.squares = dict(zip(COLOURS, rng.uniform(1.0, 1.8, 2)[:, None] * np.stack(
            [np.cos(angles), np.sin(angles)], axis=1)))
        self.colour = str(rng.choice(list(COLOURS)))
        self.text = f"fly to the {self.colour} square"
        self.position, self.segments = np.zeros(2), 0
        self.history = [self._render()]
        return self._obs(), self._info()

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action shape {action.shape} is not valid; expected {self.action_space.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError("action holds NaN or inf; every value must be finite")
        before = self.distance
        for waypoint in np.clip(action, -1.0, 1.0):
            self.position = np.clip(self.position + waypoint * STEP_M, -ARENA_M / 2, ARENA_M / 2)
            self.history.append(self._render())
        self.segments += 1
        success = self.distance < SUCCESS_M
        truncated = not success and self.segments >= self.max_segments
        info = self._info()
        if success or truncated:
            info.update(success=success, is_success=success, metrics={"position_error": self.distance},
                        class_id=self.colour)
        return self._obs(), before - self.distance + float(success), success, truncated, info

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(self.squares[self.colour] - self.position))

    def expert_action(self) -> np.ndarray:
        """(K, 2) straight segment towards the goal, stopping on it when it is within one segment."""
        per_waypoint = (self.squares[self.colour] - self.position) / (self.segment_len * STEP_M)
        return np.tile(np.clip(per_waypoint, -1.0, 1.0), (self.segment_len, 1)).astype(np.float32)

    def _pixel(self, xy: np.ndarray) -> tuple[int, int]:
        """(row, col) of a floor point in metres: x up the picture, y to the left."""
        scale = self.size / ARENA_M
        row = int(np.clip((ARENA_M / 2 - xy[0]) * scale, 0, self.size - 1))
        col = int(np.clip((ARENA_M / 2 - xy[1]) * scale, 0, self.size - 1))
        return row, col

    def _render(self) -> np.ndarray:
        frame = np.full((self.size, self.size, 3), 60, np.uint8)
        for colour, xy in self.squares.items():
            row, col = self._pixel(xy)
            frame[max(row - 1, 0):row + 1, max(col - 1, 0):col + 1] = COLOURS[colour]
        frame[self._pixel(self.position)] = 255
        return frame

    def _obs(self) -> dict[str, np.ndarray]:
        recent = self.history[1:][-self.context_frames:]
        recent = [self.history[0]] * (self.context_frames - len(recent)) + recent  # pad with the first
        state = [*self.position, self.segments / self.max_segments]
        return {
            "frames": np.stack([self.history[0], *recent]),
            "instruction": tokenize(self.text, INSTRUCTION_LEN, VOCAB_SIZE),
            "state": np.asarray(state, dtype=np.float32),
        }

    def _info(self) -> dict[str, Any]:
        return {"expert_action": self.expert_action(), "distance_to_goal": self.distance}


def make_vec_env(n_groups: int = 2, group_size: int = 4, **env_kwargs: Any) -> DummyVecEnv:
    """``n_groups * group_size`` sub-envs: GRPO resets each run of ``group_size`` to one episode."""
    return DummyVecEnv([lambda: ColourGoalEnv(**env_kwargs) for _ in range(n_groups * group_size)])


if __name__ == "__main__":  # a few steps of each learner; the training imports stay out of env workers
    from stable_baselines3 import PPO

    from sb3_worldvln import GRPO
    from sb3_worldvln.policy import WorldVLNPolicy

    venv = make_vec_env(n_groups=2, group_size=4)
    grpo = GRPO("WorldVLNPolicy", venv, group_size=4, n_steps=6, batch_size=16, policy_kwargs={"preset": "tiny"})
    grpo.learn(8 * 6)  # one rollout (2 groups x 4 members x up to 6 segments), then one update
    ppo = PPO(WorldVLNPolicy, venv, n_steps=6, batch_size=16, policy_kwargs={"preset": "tiny"})
    ppo.learn(8 * 6)
    print("GRPO and PPO trained WorldVLNPolicy on ColourGoalEnv")
