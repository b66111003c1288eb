"""Input scaling for the ``MultiInputPolicy`` baselines.

SB3 scales only image spaces (H, W, C) by 1 / 255. Neither the ``frames`` history (T, H, W, 3) nor the
``instruction`` ids (0 to vocab - 1) are images, so a stock ``MultiInputPolicy`` feeds raw values of
up to 255 and 4095 into its MLP and saturates it (behaviour cloning then barely moved the mean
action). :class:`ScaledIntegerExtractor` is SB3's ``CombinedExtractor`` with every integer-typed Box
input divided by its upper bound first (frames to [0, 1] like SB3 images; float inputs such as the
``state`` pass unchanged)::

    PPO("MultiInputPolicy", env, policy_kwargs=MLP_POLICY_KWARGS)
    PPO(ScaledMultiInputPolicy, env)  # the same, by a name rl_zoo3's yaml can hold
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import MultiInputActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor


class ScaledIntegerExtractor(CombinedExtractor):
    """``CombinedExtractor`` whose integer Box inputs are scaled to [0, 1] by their space's bounds."""

    def __init__(self, observation_space: spaces.Dict, **kwargs) -> None:
        super().__init__(observation_space, **kwargs)
        self.scales = {
            key: float(np.max(space.high)) for key, space in observation_space.spaces.items()
            if isinstance(space, spaces.Box) and np.issubdtype(space.dtype, np.integer) and np.max(space.high) > 0
        }

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        scaled = {key: value / self.scales[key] if key in self.scales else value
                  for key, value in observations.items()}
        return super().forward(scaled)


MLP_POLICY_KWARGS = {"features_extractor_class": ScaledIntegerExtractor}


class ScaledMultiInputPolicy(MultiInputActorCriticPolicy):
    """SB3's ``MultiInputPolicy`` with :class:`ScaledIntegerExtractor` as its default extractor.

    The same baseline as ``policy_kwargs=MLP_POLICY_KWARGS``, but nameable by its dotted path where a
    config cannot hold a class (rl_zoo3's yaml: ``policy: 'sb3_worldvln.mlp_baseline.ScaledMultiInputPolicy'``).
    """

    def __init__(self, *args, features_extractor_class: type[BaseFeaturesExtractor] = ScaledIntegerExtractor,
                 **kwargs) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)
