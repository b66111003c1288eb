"""Segment rewards of Action-aware GRPO (WorldVLN stage 2).

One decision segment j of group member i earns

    r_j = w_traj * r_traj + w_task * r_task + w_ref * r_ref

* ``r_traj = 1 / (1 + d)`` with ``d = 0.45 MSE_xyz + 0.45 MSE_yaw + 0.1 MSE_all`` between the executed
  segment and the expert segment, both (K, A) in normalised action units ([-1, 1]). The last action
  dimension is the heading (yaw), the others the translation; an action with a single dimension is
  all "xyz". The expert segment is the one for the state the segment was *taken from*: the
  ``expert_action`` in the info that came with the observation the policy acted on (the reset info
  for the first segment, the previous step's info afterwards), never the info returned by the step
  that executed it (that one is the expert for the next state).
* ``r_task = 1 / (1 + distance to the goal in metres)``. Dense when the env reports the distance
  (``info["distance_to_goal"]`` or ``info["goal_distance"]``) after every step: segment j gets the
  distance at its own end. Otherwise the member's final distance (``info["metrics"]["position_error"]``
  at episode end) is given to every one of its segments (an outcome reward). Where neither is
  reported the env's own reward is the task reward. The optional success bonus is an outcome term:
  ``success_bonus`` is added to the task reward of every segment of a member whose episode
  succeeded.
* ``r_ref = log pi_ref(a_seg | h) / (K * A)``, the segment log-probability under the frozen
  reference policy per action value (CE-style: a negative cross-entropy per value). Divided so that
  its scale does not grow with the segment size: the sum over 32 values of a Gaussian spreads over
  several nats across members and would drown the task reward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RewardConfig:
    """Weights of the segment reward.

    :param traj_weight: lambda_traj, weight of the expert-trajectory term (paper 0.2), >= 0.
    :param task_weight: lambda_task, weight of the goal-distance term (paper 0.7), >= 0.
    :param ref_weight: lambda_ref, weight of the reference log-probability (paper 0.1), >= 0.
    :param success_bonus: added to the task reward of every segment of a successful member, >= 0.
    :param xyz_weight, yaw_weight, all_weight: mix of the squared errors inside ``d``
        (paper 0.45 / 0.45 / 0.1), each >= 0, not all 0.
    """

    traj_weight: float = 0.2
    task_weight: float = 0.7
    ref_weight: float = 0.1
    success_bonus: float = 0.0
    xyz_weight: float = 0.45
    yaw_weight: float = 0.45
    all_weight: float = 0.1

    def __post_init__(self) -> None:
        for name in ("traj_weight", "task_weight", "ref_weight", "success_bonus", "xyz_weight",
                     "yaw_weight", "all_weight"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value!r} is not valid; it must be a finite number >= 0")
        if self.xyz_weight + self.yaw_weight + self.all_weight <= 0:
            raise ValueError("xyz_weight, yaw_weight and all_weight are all 0; at least one must be > 0")


def trajectory_distance(executed: np.ndarray, expert: np.ndarray, config: RewardConfig) -> np.ndarray:
    """The paper's weighted squared error between two segments.

    :param executed: (..., K, A) executed segment, normalised action units.
    :param expert: (..., K, A) expert segment, same units.
    :return: (...) ``xyz_weight * MSE_xyz + yaw_weight * MSE_yaw + all_weight * MSE_all``.
    """
    err = (np.asarray(executed, dtype=np.float64) - np.asarray(expert, dtype=np.float64)) ** 2
    mse_all = err.mean(axis=(-2, -1))
    if err.shape[-1] == 1:
        mse_xyz, mse_yaw = mse_all, np.zeros_like(mse_all)
    else:
        mse_xyz = err[..., :-1].mean(axis=(-2, -1))
        mse_yaw = err[..., -1].mean(axis=-1)
    return config.xyz_weight * mse_xyz + config.yaw_weight * mse_yaw + config.all_weight * mse_all


def segment_rewards(
    executed: np.ndarray,
    expert: np.ndarray,
    has_expert: np.ndarray,
    goal_distance: np.ndarray,
    has_distance: np.ndarray,
    env_reward: np.ndarray,
    ref_log_prob: np.ndarray,
    success: np.ndarray,
    valid: np.ndarray,
    config: RewardConfig,
) -> dict[str, np.ndarray]:
    """Reward terms of every segment of one round of group rollouts.

    J is the number of segment slots of the round, N the number of sub-envs; ``valid[j, n]`` says
    that sub-env n executed its group episode's segment j (a prefix of each column).

    :param executed: (J, N, K, A) executed (clipped) segments.
    :param expert: (J, N, K, A) expert segment for the state each segment started from.
    :param has_expert: (J, N) bool, the env provided that expert segment.
    :param goal_distance: (J, N) distance to the goal after the segment, metres.
    :param has_distance: (J, N) bool, the env reported the distance after that step.
    :param env_reward: (J, N) the env's own reward of the step.
    :param ref_log_prob: (J, N) log pi_ref of the segment per action value, nats.
    :param success: (N,) bool, the member's episode succeeded.
    :param valid: (J, N) bool mask of executed group segments.
    :param config: the weights.
    :return: dict with ``traj``, ``task``, ``ref`` and ``total``, each (J, N) float64, 0 where not
        valid.
    """
    valid = np.asarray(valid, dtype=bool)
    traj = np.where(has_expert, 1.0 / (1.0 + trajectory_distance(executed, expert, config)), 0.0)
    task = _task_reward(np.asarray(goal_distance, dtype=np.float64), has_distance, env_reward, valid)
    task = task + config.success_bonus * np.asarray(success, dtype=np.float64)[None, :]
    ref = np.asarray(ref_log_prob, dtype=np.float64)
    terms = {"traj": traj, "task": task, "ref": ref}
    terms = {name: np.where(valid, value, 0.0) for name, value in terms.items()}
    terms["total"] = (
        config.traj_weight * terms["traj"]
        + config.task_weight * terms["task"]
        + config.ref_weight * terms["ref"]
    )
    return terms


def _task_reward(
    goal_distance: np.ndarray, has_distance: np.ndarray, env_reward: np.ndarray, valid: np.ndarray
) -> np.ndarray:
    """(J, N) task reward, choosing per member: dense distance, final distance, or env reward."""
    has_distance = np.asarray(has_distance, dtype=bool) & valid
    dense = 1.0 / (1.0 + np.where(has_distance, goal_distance, 0.0))
    task = np.asarray(env_reward, dtype=np.float64).copy()
    lengths = valid.sum(axis=0)
    for n in np.flatnonzero(lengths):
        last = lengths[n] - 1
        if has_distance[: last + 1, n].all():
            task[:, n] = dense[:, n]
        elif has_distance[last, n]:
            task[:, n] = dense[last, n]
    return task
