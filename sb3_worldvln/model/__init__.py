"""WorldVLN model as plain torch modules (no SB3 imports): tokenizer, text encoder, world model,
action decoder and teacher, sized by :class:`WorldVLNConfig`."""

from sb3_worldvln.model.action_decoder import ActionDecoder, VideoActionTeacher, alignment_loss
from sb3_worldvln.model.config import PRESETS, WorldVLNConfig, make_config
from sb3_worldvln.model.text import TextEncoder
from sb3_worldvln.model.tokenizer import MultiScaleQuantizer, VideoTokenizer
from sb3_worldvln.model.world_model import ClipPrediction, WorldModel, WorldModelCache

__all__ = [
    "PRESETS",
    "ActionDecoder",
    "ClipPrediction",
    "MultiScaleQuantizer",
    "TextEncoder",
    "VideoActionTeacher",
    "VideoTokenizer",
    "WorldModel",
    "WorldModelCache",
    "WorldVLNConfig",
    "alignment_loss",
    "make_config",
]
