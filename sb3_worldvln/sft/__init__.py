"""Stage 1 (supervised grounding): oracle demonstrations and supervised pretraining."""

from sb3_worldvln.sft.data import DemoData, TokenCache
from sb3_worldvln.sft.demos import DemoSpec, collect_demonstrations, observation_frames
from sb3_worldvln.sft.state import TrainState
from sb3_worldvln.sft.train import SFTConfig, Trainer, build_model, supervised_pretrain

__all__ = [
    "DemoData",
    "DemoSpec",
    "SFTConfig",
    "TokenCache",
    "TrainState",
    "Trainer",
    "build_model",
    "collect_demonstrations",
    "observation_frames",
    "supervised_pretrain",
]
