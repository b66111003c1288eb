"""Aerial vision-language navigation environments (installed as ``sb3_worldvln.envs``).

This package never imports the model: environments only.
"""

from sb3_worldvln.envs.config import EnvConfig

__all__ = ["EnvConfig"]
