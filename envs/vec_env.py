"""``AerialVLNVecEnv``: all sub-envs stepped and rendered as one batch (Isaac Gym / EnvPool style)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from sb3_worldvln.envs.config import EnvConfig
from sb3_worldvln.envs.core import SimulatorCore
from sb3_worldvln.envs.spaces import action_space, observation_space
from sb3_worldvln.envs.topdown import render_overview


class AerialVLNVecEnv(VecEnv):
    """N aerial VLN episodes behind the SB3 ``VecEnv`` interface, simulated as one batch.

    Behaves exactly like ``DummyVecEnv([lambda: AerialVLNEnv(...)] * n_envs)`` (a test checks
    observations, rewards and infos for the same seeds and actions) but renders the K frames of every
    sub-env in a single renderer call. SB3 contract: finished sub-envs auto-reset (with a fresh train
    episode drawn from their RNG, like DummyVecEnv), ``infos[i]["terminal_observation"]`` holds the
    last observation and ``"TimeLimit.truncated"`` marks truncations; ``seed`` and ``set_options``
    apply to the next ``reset()``; ``reset_infos`` holds the infos of the last resets;
    ``env_method("reset", options=..., indices=[i])`` restarts sub-env i alone (evaluation's exact episodes).

    :param n_envs: number of sub-envs.
    :param suite, split, instructions, render_mode, config: as for
        :class:`~sb3_worldvln.envs.aerial_vln.AerialVLNEnv`.
    """

    supports_exact_reset = True

    def __init__(self, n_envs: int, suite: str = "uavflow", split: str = "train", instructions: str = "fixed",
                 render_mode: str | None = None, **config: Any) -> None:
        if not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs={n_envs!r} must be a positive int")
        self.config = EnvConfig.from_kwargs(suite=suite, **config)
        self.core = SimulatorCore(self.config, int(n_envs), split=split, instructions=instructions)
        self._render_mode = render_mode
        super().__init__(int(n_envs), observation_space(self.config), action_space(self.config))
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._actions: np.ndarray | None = None
        self._episode_returns = np.zeros(self.num_envs)
        self._episode_lengths = np.zeros(self.num_envs, np.int64)

    # -------------------------------------------------------------------------------- VecEnv API

    def reset(self):
        rngs = [self._rng(i, self._seeds[i]) for i in range(self.num_envs)]
        self.reset_infos = self.core.reset_slots(list(range(self.num_envs)), rngs,
                                                 [o or None for o in self._options])
        self._reset_seeds()
        self._reset_options()
        self._episode_returns[:] = 0
        self._episode_lengths[:] = 0
        return self.core.observations()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = self.core.check_actions(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        rewards, terminated, truncated, infos = self.core.step(self._actions)
        self._actions = None
        self._episode_returns += rewards
        self._episode_lengths += 1
        dones = terminated | truncated
        for i, info in enumerate(infos):
            info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])  # as DummyVecEnv
        obs = self.core.observations()
        done_idx = np.flatnonzero(dones).tolist()
        if done_idx:
            terminal = {k: v[done_idx] for k, v in obs.items()}
            for j, i in enumerate(done_idx):
                infos[i]["terminal_observation"] = {k: v[j] for k, v in terminal.items()}
                infos[i]["episode"] = {"r": float(self._episode_returns[i]),
                                       "l": int(self._episode_lengths[i])}
                self._episode_returns[i] = 0
                self._episode_lengths[i] = 0
            reset_infos = self.core.reset_slots(done_idx, [self._rng(i, None) for i in done_idx],
                                                [None] * len(done_idx))
            for i, info in zip(done_idx, reset_infos):
                self.reset_infos[i] = info
            fresh = self.core.observations(done_idx)
            for k in obs:
                obs[k][done_idx] = fresh[k]
        return obs, rewards, dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [self._sub_attr(attr_name, i) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"AerialVLNVecEnv sub-envs share one batched core; cannot set {attr_name!r} "
                             f"per sub-env (set it on the vec env or pass it at construction)")

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list:
        methods = {"get_episode": lambda i: self.core.slots[i].episode,
                   "render": lambda i: render_overview(self.core, i), "reset": self._reset_one}
        if method_name not in methods:
            raise AttributeError(f"sub-env method {method_name!r} is not available; valid: {sorted(methods)}")
        return [methods[method_name](i, *method_args, **method_kwargs) for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [render_overview(self.core, i) for i in range(self.num_envs)]

    # ----------------------------------------------------------------------------------- helpers

    def _reset_one(self, i: int, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """``env_method("reset", options=..., indices=[i])``: restart sub-env i alone, as
        ``DummyVecEnv`` does through its sub-env's ``reset``; returns its observation and reset info."""
        self.reset_infos[i] = self.core.reset_slots([i], [self._rng(i, seed)], [options])[0]
        self._episode_returns[i] = 0
        self._episode_lengths[i] = 0
        return {k: v[0] for k, v in self.core.observations([i]).items()}, self.reset_infos[i]

    def _sub_attr(self, name: str, i: int) -> Any:
        if name == "render_mode":
            return self._render_mode
        if name == "episode":
            return self.core.slots[i].episode if self.core.slots[i] is not None else None
        if name == "instructions":
            return self.core.default_instructions
        if name in ("config", "supports_exact_reset", "observation_space", "action_space"):
            return getattr(self, name)
        raise AttributeError(f"sub-env attribute {name!r} is not available; valid: render_mode, episode, "
                             f"instructions, config, supports_exact_reset, observation_space, action_space")

    def _rng(self, i: int, seed: int | None) -> np.random.Generator:
        """The sub-env's RNG, seeded like ``gymnasium.Env.reset(seed=...)`` seeds ``np_random``."""
        if seed is not None or self._rngs[i] is None:
            self._rngs[i], _ = seeding.np_random(seed)
        return self._rngs[i]
