"""sb3-worldvln: WorldVLN, an autoregressive world-action model for aerial VLN, as an SB3 plugin.

``import sb3_worldvln`` registers the env ids ``worldvln/UAVFlow-v0`` and ``worldvln/IndoorUAV-v0``.
"""

from sb3_worldvln.env_util import make_vec_env
from sb3_worldvln.envs import AERIAL_VLN_IDS, EnvConfig
from sb3_worldvln.grpo import GRPO

__version__ = "0.1.0"
__all__ = ["AERIAL_VLN_IDS", "GRPO", "EnvConfig", "__version__", "make_vec_env"]
