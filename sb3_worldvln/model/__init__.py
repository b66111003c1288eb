"""WorldVLN model as plain torch modules (no SB3 imports): tokenizer, text encoder, world model,
action decoder and teacher, sized by :class:`WorldVLNConfig`."""

from sb3_worldvln.model.config import PRESETS, WorldVLNConfig, make_config
from sb3_worldvln.model.text import TextEncoder
from sb3_worldvln.model.tokenizer import MultiScaleQuantizer, VideoTokenizer

__all__ = ["PRESETS", "MultiScaleQuantizer", "TextEncoder", "VideoTokenizer", "WorldVLNConfig", "make_config"]
