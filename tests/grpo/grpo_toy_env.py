"""A tiny goal-reaching env with the aerial-VLN env contract, for testing GRPO without the simulator."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv

SPLITS = ("train", "val", "test")


class GoalReachEnv(gym.Env):
    """Fly a point in the plane to a goal; the optimal behaviour (the expert) is a straight line.

    * Action: Box(-1, 1, (K, 2)), K waypoints of (dx, dy), ``step_m`` metres per unit each.
    * Observation: ``{"delta": goal - position, "position": position}`` (metres, float32), or the two
      concatenated into one Box(4,) with ``dict_obs=False``.
    * Episode: starts at the origin, goal 1.5 to 2.5 m away in a random direction. Ends with success
      when within ``success_radius`` of the goal, on a stop (every waypoint moves < 3 cm), or by
      truncation after ``max_segments``.
    * Reward: metres of progress towards the goal, + 1 on success.
    * Info: ``expert_action`` (K, 2) for the state of the returned observation (reset info too),
      ``distance_to_goal`` (metres) every step, ``episode_id``, ``split``; at the end ``success``,
      ``metrics`` {position_error}, ``class_id`` ("east" / "west", side of the goal).
    * Exact reset: ``reset(options={"episode_id": i, "split": s})`` reproduces the episode exactly
      (``exact=True``, the env then declares ``supports_exact_reset``); with ``exact=False`` options
      are ignored and the episode is drawn from the env's seeded RNG.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        dict_obs: bool = True,
        exact: bool = True,
        segment_len: int = 2,
        max_segments: int = 4,
        step_m: float = 0.5,
        success_radius: float = 0.3,
    ):
        self.segment_len, self.max_segments = segment_len, max_segments
        self.step_m, self.success_radius = step_m, success_radius
        self.dict_obs = dict_obs
        if exact:
            self.supports_exact_reset = True
        self.exact = exact
        self.action_space = spaces.Box(-1.0, 1.0, (segment_len, 2), dtype=np.float32)
        vec = spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32)
        if dict_obs:
            self.observation_space = spaces.Dict({"delta": vec, "position": vec})
        else:
            self.observation_space = spaces.Box(-np.inf, np.inf, (4,), dtype=np.float32)
        self.position = np.zeros(2)
        self.goal = np.ones(2)
        self.segments = 0
        self.episode_id, self.split = -1, "train"

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if self.exact and "episode_id" in options:
            self.episode_id, self.split = int(options["episode_id"]), options.get("split", "train")
            rng = np.random.default_rng([self.episode_id, SPLITS.index(self.split)])
        else:
            self.episode_id, rng = -1, self.np_random
        angle, radius = rng.uniform(-np.pi, np.pi), rng.uniform(1.5, 2.5)
        self.goal = radius * np.array([np.cos(angle), np.sin(angle)])
        self.position = np.zeros(2)
        self.segments = 0
        return self._obs(), self._info()

    def step(self, action: np.ndarray):
        waypoints = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0).reshape(self.segment_len, 2)
        before = self.distance
        self.position = self.position + waypoints.sum(axis=0) * self.step_m
        self.segments += 1
        success = self.distance < self.success_radius
        stopped = bool(np.all(np.abs(waypoints) * self.step_m < 0.03))
        terminated = success or stopped
        truncated = not terminated and self.segments >= self.max_segments
        info = self._info()
        if terminated or truncated:
            info.update(
                success=bool(success),
                metrics={"position_error": self.distance, "success": bool(success)},
                class_id="east" if self.goal[0] > 0 else "west",
            )
        reward = before - self.distance + float(success)
        return self._obs(), reward, terminated, truncated, info

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(self.goal - self.position))

    def expert_action(self) -> np.ndarray:
        """(K, 2) straight segment to the goal, reaching it when it is within one segment."""
        per_waypoint = (self.goal - self.position) / (self.segment_len * self.step_m)
        return np.tile(np.clip(per_waypoint, -1.0, 1.0), (self.segment_len, 1)).astype(np.float32)

    def _obs(self):
        delta = (self.goal - self.position).astype(np.float32)
        position = self.position.astype(np.float32)
        if self.dict_obs:
            return {"delta": delta, "position": position}
        return np.concatenate([delta, position])

    def _info(self) -> dict[str, Any]:
        return {
            "expert_action": self.expert_action(),
            "distance_to_goal": self.distance,
            "episode_id": self.episode_id,
            "split": self.split,
        }


def make_vec_env(n_envs: int = 8, **kwargs) -> DummyVecEnv:
    return DummyVecEnv([lambda: GoalReachEnv(**kwargs) for _ in range(n_envs)])


def evaluate(model, episode_ids=range(32), split: str = "val", **kwargs) -> tuple[float, float]:
    """Deterministic mean final distance (metres) and success rate on fixed episodes."""
    env = GoalReachEnv(**kwargs)
    distances, successes = [], []
    for episode_id in episode_ids:
        obs, _ = env.reset(options={"episode_id": episode_id, "split": split})
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        distances.append(info["metrics"]["position_error"])
        successes.append(info["success"])
    return float(np.mean(distances)), float(np.mean(successes))
