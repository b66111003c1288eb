"""Aerial vision-language navigation environments (installed as ``sb3_worldvln.envs``).

Importing this package registers the gymnasium ids (entry points are strings, so nothing heavy is
imported until an env is made). This package never imports the model: environments only.
"""

import gymnasium as gym

from sb3_worldvln.envs.config import EnvConfig, InterfaceConfig
from sb3_worldvln.envs.highway import HIGHWAY_IDS, register_highway_envs

# env id -> constructor kwargs of AerialVLNEnv / AerialVLNVecEnv
AERIAL_VLN_IDS: dict[str, dict] = {
    "worldvln/UAVFlow-v0": {"suite": "uavflow"},
    "worldvln/IndoorUAV-v0": {"suite": "indoor"},
}


def register_envs() -> None:
    """Register the project's env ids with gymnasium (idempotent)."""
    for env_id, kwargs in AERIAL_VLN_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="sb3_worldvln.envs.aerial_vln:AerialVLNEnv", kwargs=kwargs)


register_envs()
register_highway_envs()

__all__ = ["AERIAL_VLN_IDS", "HIGHWAY_IDS", "EnvConfig", "InterfaceConfig", "register_envs"]
