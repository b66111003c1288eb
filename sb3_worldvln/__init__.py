"""sb3-worldvln: WorldVLN, an autoregressive world-action model for aerial VLN, as an SB3 plugin."""

from sb3_worldvln.envs import EnvConfig

__version__ = "0.1.0"
__all__ = ["EnvConfig", "__version__"]
