"""Rollout storage for group rollouts.

Slots are indexed ``(round, segment, env)``: a round is one reset of every sub-env followed by steps
until each member of each group has ended (or ``n_steps`` segments). Sub-envs
``[g * G, (g + 1) * G)`` form group g. ``valid[r, j, n]`` marks the segments that belong to the
group episode of env n in round r; everything else (steps after a member ended, while its sub-env
runs an unrelated auto-reset episode, and unused slots) is masked: never sampled, never part of an
advantage. Observations are kept in their space's dtype (uint8 frames stay uint8).
"""

from __future__ import annotations

from collections.abc import Generator
from typing import NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_worldvln.devices import to_device
from sb3_worldvln.grpo.advantages import group_advantages
from sb3_worldvln.grpo.rewards import RewardConfig, segment_rewards

TensorObs = th.Tensor | dict[str, th.Tensor]


class GroupRolloutSamples(NamedTuple):
    """A minibatch of executed segments (B of them); tensors on the buffer's device.

    ``observations`` (B, *obs_shape) or a dict of those; ``actions`` (B, action_dim) as sampled
    (before clipping to the action bounds); ``old_log_prob``, ``ref_log_prob``, ``advantages`` (B,);
    ``extras`` the policy's extra per-segment tensors (latent tokens), (B, ...) each.
    """

    observations: TensorObs
    actions: th.Tensor
    old_log_prob: th.Tensor
    ref_log_prob: th.Tensor
    advantages: th.Tensor
    extras: dict[str, th.Tensor]


class GroupRolloutBuffer:
    """Segments of ``n_rounds`` rounds of group rollouts on ``n_envs`` sub-envs.

    :param n_steps: segment slots per round (the longest a group episode may run in a rollout).
    :param n_rounds: rounds per rollout.
    :param observation_space: Box or Dict observation space.
    :param action_space: Box action space of shape (K, A) or (A,).
    :param n_envs: sub-envs, a multiple of ``group_size``.
    :param group_size: G, members per group (>= 2).
    :param device: where ``get`` puts its tensors.
    """

    def __init__(
        self,
        n_steps: int,
        n_rounds: int,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        n_envs: int,
        group_size: int,
        device: th.device | str = "cpu",
    ):
        if n_envs % group_size != 0:
            raise ValueError(f"n_envs={n_envs} is not a multiple of group_size={group_size}")
        self.n_steps, self.n_rounds, self.n_envs, self.group_size = n_steps, n_rounds, n_envs, group_size
        self.observation_space, self.action_space = observation_space, action_space
        self.device = th.device(device)
        shape = action_space.shape
        self.segment_shape = tuple(shape) if len(shape) == 2 else (1, int(np.prod(shape)))
        self.action_dim = int(np.prod(shape))
        self.reset()

    @property
    def n_groups(self) -> int:
        return self.n_envs // self.group_size

    def reset(self) -> None:
        """Empty the buffer (every slot masked)."""
        slots = (self.n_rounds, self.n_steps, self.n_envs)
        if isinstance(self.observation_space, spaces.Dict):
            self.observations: np.ndarray | dict[str, np.ndarray] = {
                key: np.zeros(slots + space.shape, dtype=space.dtype)
                for key, space in self.observation_space.spaces.items()
            }
        else:
            space = self.observation_space
            self.observations = np.zeros(slots + space.shape, dtype=space.dtype)
        self.actions = np.zeros(slots + (self.action_dim,), dtype=np.float32)
        self.executed = np.zeros(slots + self.segment_shape, dtype=np.float32)
        self.expert = np.zeros(slots + self.segment_shape, dtype=np.float32)
        self.has_expert = np.zeros(slots, dtype=bool)
        self.log_prob = np.zeros(slots, dtype=np.float32)
        self.ref_log_prob = np.zeros(slots, dtype=np.float32)
        self.env_reward = np.zeros(slots, dtype=np.float32)
        self.goal_distance = np.zeros(slots, dtype=np.float32)
        self.has_distance = np.zeros(slots, dtype=bool)
        self.valid = np.zeros(slots, dtype=bool)
        self.success = np.zeros((self.n_rounds, self.n_envs), dtype=bool)
        self.extras: dict[str, np.ndarray] = {}
        self.rewards: dict[str, np.ndarray] = {}
        self.advantages = np.zeros(slots, dtype=np.float32)
        self.zero_std = np.zeros(0, dtype=bool)

    def add(
        self,
        round_index: int,
        step: int,
        obs: np.ndarray | dict[str, np.ndarray],
        actions: np.ndarray,
        log_prob: np.ndarray,
        ref_log_prob: np.ndarray,
        executed: np.ndarray,
        expert: np.ndarray,
        has_expert: np.ndarray,
        env_reward: np.ndarray,
        goal_distance: np.ndarray,
        has_distance: np.ndarray,
        valid: np.ndarray,
        extras: dict[str, np.ndarray] | None = None,
    ) -> None:
        """Store one step of every sub-env (arrays with leading dim n_envs).

        :param obs: the observation the segment was chosen from.
        :param actions: (N, action_dim) sampled actions; ``executed`` (N, K, A) clipped ones.
        :param expert: (N, K, A) expert segment for ``obs``'s state; ``has_expert`` (N,) bool.
        :param env_reward, goal_distance: (N,) from the step; ``has_distance`` (N,) bool.
        :param valid: (N,) bool, the step belongs to the sub-env's group episode.
        :param extras: per-segment tensors of a latent policy, (N, ...) each; allocated on first use.
        """
        slot = (round_index, step)
        if isinstance(self.observations, dict):
            for key, value in obs.items():
                self.observations[key][slot] = value
        else:
            self.observations[slot] = obs
        self.actions[slot] = actions.reshape(self.n_envs, self.action_dim)
        self.executed[slot] = executed.reshape((self.n_envs, *self.segment_shape))
        self.expert[slot] = expert.reshape((self.n_envs, *self.segment_shape))
        self.has_expert[slot] = has_expert
        self.log_prob[slot] = log_prob
        self.ref_log_prob[slot] = ref_log_prob
        self.env_reward[slot] = env_reward
        self.goal_distance[slot] = goal_distance
        self.has_distance[slot] = has_distance
        self.valid[slot] = valid
        for key, value in (extras or {}).items():
            if key not in self.extras:
                self.extras[key] = np.zeros((self.n_rounds, self.n_steps, *value.shape), dtype=value.dtype)
            self.extras[key][slot] = value

    def compute_rewards_and_advantages(
        self, config: RewardConfig, mode: str = "segment", decay: float = 0.9, eps: float = 1e-4
    ) -> None:
        """Fill ``rewards`` (``traj``, ``task``, ``ref``, ``total``: (R, J, N)), ``advantages`` and
        ``zero_std`` (one bool per statistic cell) from the stored steps."""
        terms = [
            segment_rewards(
                self.executed[r], self.expert[r], self.has_expert[r], self.goal_distance[r],
                self.has_distance[r], self.env_reward[r], self.ref_log_prob[r] / self.action_dim,
                self.success[r], self.valid[r], config,
            )
            for r in range(self.n_rounds)
        ]
        self.rewards = {name: np.stack([t[name] for t in terms]) for name in terms[0]}
        used = self.valid.any(axis=(1, 2))
        advantages = np.zeros(self.valid.shape, dtype=np.float64)
        if used.any():
            grouped = self._to_groups(self.rewards["total"][used]), self._to_groups(self.valid[used])
            adv, self.zero_std = group_advantages(*grouped, mode=mode, decay=decay, eps=eps)
            advantages[used] = self._from_groups(adv)
        self.advantages = advantages.astype(np.float32)

    def _to_groups(self, x: np.ndarray) -> np.ndarray:
        """(R, J, N) -> (R, n_groups, G, J)."""
        rounds, steps = x.shape[:2]
        return x.transpose(0, 2, 1).reshape(rounds, self.n_groups, self.group_size, steps)

    def _from_groups(self, x: np.ndarray) -> np.ndarray:
        """(R, n_groups, G, J) -> (R, J, N)."""
        rounds, steps = x.shape[0], x.shape[-1]
        return x.reshape(rounds, self.n_envs, steps).transpose(0, 2, 1)

    def get(
        self, batch_size: int | None = None, rng: np.random.Generator | None = None
    ) -> Generator[GroupRolloutSamples, None, None]:
        """Shuffled minibatches of the valid segments only (``batch_size=None``: one batch of all)."""
        indices = np.flatnonzero(self.valid.reshape(-1))
        rng = rng if rng is not None else np.random.default_rng()
        indices = rng.permutation(indices)
        batch_size = batch_size or len(indices)
        for start in range(0, len(indices), batch_size):
            yield self._samples(indices[start : start + batch_size])

    def _samples(self, flat: np.ndarray) -> GroupRolloutSamples:
        def take(array: np.ndarray) -> th.Tensor:
            return to_device(array.reshape(-1, *array.shape[3:])[flat], self.device)

        if isinstance(self.observations, dict):
            observations: TensorObs = {key: take(value) for key, value in self.observations.items()}
        else:
            observations = take(self.observations)
        return GroupRolloutSamples(
            observations=observations,
            actions=take(self.actions),
            old_log_prob=take(self.log_prob),
            ref_log_prob=take(self.ref_log_prob),
            advantages=take(self.advantages),
            extras={key: take(value) for key, value in self.extras.items()},
        )
