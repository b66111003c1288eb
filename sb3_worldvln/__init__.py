"""sb3-worldvln: WorldVLN, an autoregressive world-action model for aerial VLN, as an SB3 plugin.

``import sb3_worldvln`` registers the env ids ``worldvln/UAVFlow-v0`` and ``worldvln/IndoorUAV-v0``.
``GRPO`` and ``make_vec_env`` are imported on first use, so that importing the package (as every
SubprocVecEnv worker does) does not pull in torch.
"""

from typing import Any

from sb3_worldvln.envs import AERIAL_VLN_IDS, EnvConfig

__version__ = "0.1.0"
__all__ = ["AERIAL_VLN_IDS", "GRPO", "EnvConfig", "__version__", "make_vec_env"]

_LAZY = {"GRPO": "sb3_worldvln.grpo", "make_vec_env": "sb3_worldvln.env_util"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sb3_worldvln' has no attribute {name!r}")
