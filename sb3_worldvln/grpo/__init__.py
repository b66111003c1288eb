"""Action-aware GRPO (WorldVLN stage 2) as a Stable-Baselines3 on-policy algorithm."""

from sb3_worldvln.grpo.advantages import ADVANTAGE_MODES, group_advantages
from sb3_worldvln.grpo.buffer import GroupRolloutBuffer, GroupRolloutSamples
from sb3_worldvln.grpo.callbacks import InitFromCheckpoint
from sb3_worldvln.grpo.grpo import GRPO
from sb3_worldvln.grpo.loss import grpo_loss, k3_kl
from sb3_worldvln.grpo.rewards import RewardConfig, segment_rewards, trajectory_distance

__all__ = [
    "ADVANTAGE_MODES",
    "GRPO",
    "GroupRolloutBuffer",
    "GroupRolloutSamples",
    "InitFromCheckpoint",
    "RewardConfig",
    "grpo_loss",
    "group_advantages",
    "k3_kl",
    "segment_rewards",
    "trajectory_distance",
]
