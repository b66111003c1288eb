"""Where a stage-1 run stands (:class:`TrainState`) and the checkpoint file that carries it.

A checkpoint (``checkpoint.pt``, :func:`torch.save` of a dict) is format 2::

    {"format": 2, "config": asdict(SFTConfig), "state": TrainState.to_checkpoint(),
     "modules": {"policy", "teacher", "goal_head", "language_head": state dicts or None}}

Checkpoints written before the format had a number (format 1: the state an untyped dict, optimizers,
weight average and RNG states beside it) are converted on load by :func:`upgrade_checkpoint`.
"""

from __future__ import annotations

import io
import os
import pickle
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from sb3_worldvln.average import WeightAverage
from sb3_worldvln.io import atomic_write_bytes
from sb3_worldvln.sft.config import PHASES

CHECKPOINT_FORMAT = 2
MODULES = ("policy", "teacher", "goal_head", "language_head")
_COUNTERS = ("phase", "step", "elapsed", "total_steps", "samples", "train_seconds")


class CheckpointError(ValueError):
    """A ``checkpoint.pt`` this version cannot read (the message is one line naming the fix)."""


def smoothed_loss(average: float | None, value: float) -> float:
    """The running average of a phase's loss after one more step's ``value`` (about the last 50
    steps): what the reports show and the tokenizer's keep-best compares."""
    return value if average is None else 0.98 * average + 0.02 * value


@dataclass
class PhaseStats:
    """A finished phase: its steps and training seconds."""

    steps: int
    seconds: float


@dataclass
class BestTokenizer:
    """The tokenizer phase's best weights so far: at ``step``, smoothed ``reconstruction`` loss."""

    step: int
    reconstruction: float
    weights: dict[str, torch.Tensor]


@dataclass
class TrainState:
    """Everything of a stage-1 run but the model's weights: what a checkpoint restores.

    :param phase: the phase running (one of :data:`~sb3_worldvln.sft.config.PHASES`, or ``"done"``).
    :param step, elapsed: steps and training seconds of ``phase`` so far.
    :param total_steps, samples, train_seconds: steps, samples (every data-parallel rank's) and training
        seconds of all phases (evaluation excluded): the clock of snapshots, averaging and the logs.
    :param phase_stats: the finished phases' steps and seconds.
    :param loss_ema: per phase, per loss name its smoothed value (:func:`smoothed_loss`).
    :param history: the evaluation records, oldest first.
    :param snapshots: the snapshots taken: ``{"minutes", "total_steps", "main_steps"}`` each.
    :param next_eval: main-phase seconds of the next periodic evaluation (None: not yet scheduled).
    :param tokenizer_kept: where keep-best froze the tokenizer: ``{"step", "reconstruction",
        "last_step", "last_reconstruction"}``, or None.
    :param best_tokenizer: the tokenizer phase's best weights while it runs, else None.
    :param optimizers: per phase its AdamW (made on first use; the learning-rate schedule is a function
        of ``step`` and ``elapsed``, so it has no state of its own).
    :param weight_average: the running mean of the main phase's policy weights.
    :param rng: the generator that draws the sample indices of every batch.
    """

    phase: str = PHASES[0]
    step: int = 0
    elapsed: float = 0.0
    total_steps: int = 0
    samples: int = 0
    train_seconds: float = 0.0
    phase_stats: dict[str, PhaseStats] = field(default_factory=dict)
    loss_ema: dict[str, dict[str, float]] = field(default_factory=dict)
    history: list[dict] = field(default_factory=list)
    snapshots: list[dict] = field(default_factory=list)
    next_eval: float | None = None
    tokenizer_kept: dict | None = None
    best_tokenizer: BestTokenizer | None = None
    optimizers: dict[str, torch.optim.Optimizer] = field(default_factory=dict)
    weight_average: WeightAverage = field(default_factory=WeightAverage)
    rng: np.random.Generator = field(default_factory=np.random.default_rng)

    def start_phase(self, phase: str) -> None:
        self.phase, self.step, self.elapsed = phase, 0, 0.0

    def record_step(self, scalars: dict[str, float], seconds: float, samples: int) -> None:
        """Count one step of the current phase that took ``seconds`` and returned ``scalars``."""
        ema = self.loss_ema.setdefault(self.phase, {})
        for key, value in scalars.items():
            ema[key] = smoothed_loss(ema.get(key), value)
        self.elapsed += seconds
        self.train_seconds += seconds
        self.step += 1
        self.total_steps += 1
        self.samples += samples

    def to_checkpoint(self) -> dict:
        """A dict of plain values, tensors and state dicts (``torch.save`` writes it; no pickled classes
        of this package), with the process's torch RNG state."""
        best = self.best_tokenizer
        return {
            **{name: getattr(self, name) for name in _COUNTERS},
            "phase_stats": {name: {"steps": s.steps, "seconds": s.seconds} for name, s in self.phase_stats.items()},
            "loss_ema": self.loss_ema,
            "history": self.history,
            "snapshots": self.snapshots,
            "next_eval": self.next_eval,
            "tokenizer_kept": self.tokenizer_kept,
            "best_tokenizer": None if best is None else {"step": best.step, "reconstruction": best.reconstruction,
                                                         "weights": best.weights},
            "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
            "weight_average": self.weight_average.state_dict(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
        }

    @classmethod
    def from_checkpoint(cls, saved: dict, optimizer: Callable[[str], torch.optim.Optimizer],
                        device: torch.device | str = "cpu") -> TrainState:
        """The state :meth:`to_checkpoint` saved; restores the process's torch RNG state too.

        :param optimizer: makes a phase's optimizer over its parameters (its saved state is loaded into it,
            onto the parameters' device).
        :param device: where the run's weights live; the weight average's sums are moved there (a checkpoint
            is read onto the CPU, whatever device wrote it).
        """
        best = saved["best_tokenizer"]
        state = cls(
            **{name: saved[name] for name in _COUNTERS},
            phase_stats={name: PhaseStats(**s) for name, s in saved["phase_stats"].items()},
            loss_ema=saved["loss_ema"],
            history=saved["history"],
            snapshots=saved["snapshots"],
            next_eval=saved["next_eval"],
            tokenizer_kept=saved["tokenizer_kept"],
            best_tokenizer=None if best is None else BestTokenizer(**best),
        )
        for name, opt_state in saved["optimizers"].items():
            state.optimizers[name] = optimizer(name)
            state.optimizers[name].load_state_dict(opt_state)
        if saved["weight_average"]:
            average = saved["weight_average"]
            state.weight_average.load_state_dict({**average, "sums": {name: value.to(device) for name, value
                                                                      in average["sums"].items()}})
        state.rng.bit_generator.state = saved["rng"]
        torch.set_rng_state(saved["torch_rng"])
        return state


def save_checkpoint(path: str | os.PathLike, config: dict, state: TrainState, modules: dict[str, dict | None]) -> None:
    """Write a format-2 checkpoint atomically (a crash never leaves a truncated file).

    :param config: the run's ``asdict(SFTConfig)``.
    :param modules: state dict (or None) of each of :data:`MODULES`.
    """
    payload = {"format": CHECKPOINT_FORMAT, "config": config, "state": state.to_checkpoint(), "modules": modules}
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def load_checkpoint(path: str | os.PathLike) -> dict:
    """The checkpoint at ``path`` as format 2 (:func:`upgrade_checkpoint`).

    :raises CheckpointError: a file ``torch.load`` cannot read, or not a stage-1 checkpoint.
    """
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except (RuntimeError, EOFError, pickle.UnpicklingError) as error:
        raise CheckpointError(f"{os.fspath(path)} is not readable ({type(error).__name__}: "
                              f"{str(error).splitlines()[0] if str(error) else 'truncated'}); start the run afresh "
                              "without --resume or in another --out") from None
    return upgrade_checkpoint(payload, os.fspath(path))


def upgrade_checkpoint(payload: dict, path: str = "checkpoint") -> dict:
    """``payload`` in format 2: as it is, or converted from format 1 (before the format had a number).

    :raises CheckpointError: a payload that is neither (one line naming ``path``, the formats read and the fix).
    """
    version = payload.get("format", 1) if isinstance(payload, dict) else None
    if version == CHECKPOINT_FORMAT:
        return payload
    if version != 1 or not {"state", "policy", "optimizers", "rng", "torch_rng"} <= set(payload):
        raise CheckpointError(f"{path} is not a stage-1 checkpoint this version reads (format "
                         f"{version!r}; valid: 1 or {CHECKPOINT_FORMAT}); start the run afresh without --resume "
                         "or in another --out")
    old = payload["state"]
    state = {
        **{name: old[name] for name in _COUNTERS},
        "phase_stats": old["phase_stats"],
        "loss_ema": old.get("loss_ema", {}),
        "history": old["history"],
        "snapshots": old.get("snapshots", []),
        "next_eval": old.get("next_eval"),
        "tokenizer_kept": old.get("tokenizer_kept"),
        "best_tokenizer": payload.get("best_tokenizer"),  # absent from the oldest checkpoints
        "optimizers": payload["optimizers"],
        "weight_average": payload.get("weight_average"),
        "rng": payload["rng"],
        "torch_rng": payload["torch_rng"],
    }
    return {"format": CHECKPOINT_FORMAT, "config": payload.get("config"), "state": state,
            "modules": {name: payload.get(name) for name in MODULES}}
