"""Validated configuration of the aerial VLN simulator."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from sb3_worldvln.envs.text import canonical_tokenizer_name

SUITES = ("uavflow", "indoor")
SPLITS = ("train", "val", "test")


@dataclass(kw_only=True)
class InterfaceConfig:
    """What sizes the observations and actions every drone env of this project shares: the simulator's
    :class:`EnvConfig` and the real vehicles' ``MAVLinkEnvConfig`` both extend it, so a policy trained
    in simulation meets the same spaces, waypoint scales and stop rule in flight.

    :param height, width: frame size, pixels (16 to 512).
    :param segment_len: K, waypoints per action segment (1 to 64); one ``step`` records K frames.
    :param context_frames: recent frames kept in the observation after the first frame, so
        ``frames`` holds ``1 + context_frames`` frames (1 to 64).
    :param max_segments: episode truncation, in segments (1 to 10,000).
    :param step_m: metres per unit of normalised translation action, per waypoint.
    :param step_yaw_deg: degrees per unit of normalised yaw action, per waypoint.
    :param instruction_len: L, token ids per instruction (padded / truncated; 4 to 1024).
    :param vocab_size: size of the hashed sub-word vocabulary (64 to 2**24); a vocabulary tokenizer
        has its own fixed size and ignores it.
    :param tokenizer: instruction tokenizer, ``"hashed"`` (default), ``"glove"`` (a fixed English
        vocabulary matching the model's pretrained GloVe table) or ``"minilm"`` (all-MiniLM-L6-v2's
        word pieces, for its frozen encoder; extra ``minilm``); see ``sb3_worldvln.envs.text``.
    :param stop_translation_m, stop_yaw_deg: a segment whose every waypoint moves less than both
        ends the episode (the benchmarks' near-zero-motion stop).
    """

    height: int = 64
    width: int = 64
    segment_len: int = 8
    context_frames: int = 8
    max_segments: int = 20
    step_m: float = 0.5
    step_yaw_deg: float = 15.0
    instruction_len: int = 48
    vocab_size: int = 4096
    tokenizer: str = "hashed"
    stop_translation_m: float = 0.03
    stop_yaw_deg: float = 1.0

    def __post_init__(self) -> None:
        _check_range("height", self.height, 16, 512)
        _check_range("width", self.width, 16, 512)
        _check_range("segment_len", self.segment_len, 1, 64)
        _check_range("context_frames", self.context_frames, 1, 64)
        _check_range("max_segments", self.max_segments, 1, 10_000)
        _check_range("instruction_len", self.instruction_len, 4, 1024)
        _check_range("vocab_size", self.vocab_size, 64, 1 << 24)
        canonical_tokenizer_name(self.tokenizer)
        for name in ("step_m", "step_yaw_deg", "stop_translation_m", "stop_yaw_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be > 0")

    @property
    def num_frames(self) -> int:
        """T_ctx, frames in the observation: the first frame plus ``context_frames`` recent ones."""
        return 1 + self.context_frames


@dataclass
class EnvConfig(InterfaceConfig):
    """Everything that sizes an :class:`~sb3_worldvln.envs.aerial_vln.AerialVLNEnv`: the fields of
    :class:`InterfaceConfig` (keyword-only: frame size, K, context, instruction encoding, waypoint
    scales, stop rule) and these.

    :param suite: task suite, one of ``"uavflow"`` (outdoor, UAV-Flow classes) or ``"indoor"``
        (IndoorUAV-style compositions).
    :param fov_deg: horizontal field of view of the pinhole camera, degrees.
    :param camera_pitch_deg: camera pitch, degrees (negative looks down).
    :param progress_weight: reward per metre of position-error decrease.
    :param yaw_progress_weight: reward per radian of yaw-error decrease.
    :param success_bonus: reward added at the end of a successful episode.
    :param time_cost: reward subtracted per segment.
    """

    suite: str = "uavflow"
    fov_deg: float = 90.0
    camera_pitch_deg: float = -15.0
    progress_weight: float = 0.2
    yaw_progress_weight: float = 0.3
    success_bonus: float = 1.0
    time_cost: float = 0.01

    def __post_init__(self) -> None:
        if self.suite not in SUITES:
            raise ValueError(f"suite={self.suite!r} is not valid; choose one of {SUITES}")
        super().__post_init__()
        _check_range("fov_deg", self.fov_deg, 10.0, 170.0)
        _check_range("camera_pitch_deg", self.camera_pitch_deg, -89.0, 89.0)

    @classmethod
    def from_kwargs(cls, **kwargs) -> EnvConfig:
        """Build from keyword arguments, with an error listing the valid names for unknown ones."""
        unknown = set(kwargs) - cls.field_names()
        if unknown:
            raise TypeError(f"unknown env arguments {sorted(unknown)}; valid: {sorted(cls.field_names())}")
        return cls(**kwargs)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def field_names(cls) -> set[str]:
        return {f.name for f in fields(cls)}


def _check_range(name: str, value, low, high) -> None:
    if not (low <= value <= high):
        raise ValueError(f"{name}={value!r} is out of range; valid: {low} to {high}")
