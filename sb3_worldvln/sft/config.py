"""Stage-1 settings (:class:`SFTConfig`) and the names of its phases; no torch import."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

PHASES = ("tokenizer", "cache", "teacher", "align", "main")
PRESETS = ("tiny", "small", "base")  # sb3_worldvln.model.config.PRESETS, named without importing torch
DECODER_LATENTS = ("gt", "predicted", "both")
LR_SCHEDULES = ("constant", "cosine")


@dataclass
class SFTConfig:
    """Stage-1 settings.

    :param preset: model preset (``tiny``, ``small``, ``base``); ``model_overrides`` any config field.
    :param minutes: total wall-clock budget of all phases, minutes (evaluation time excluded).
    :param tokenizer_share, teacher_share, align_share: shares of ``minutes`` for those phases; the
        main phase gets the rest, less the time the cache phase took (it always runs to completion).
    :param min_main_steps: the main phase's floor: it takes at least this many steps (or its
        ``max_steps``, if lower) even past its time budget, so a machine too slow for ``minutes`` (a
        loaded one once spent a demo's whole 151-second main budget caching tokens) still saves a
        trained policy, and says by how much it overruns. 0: the clock alone decides.
    :param teacher: run the teacher and alignment phases (default: at equal wall time the aligned,
        teacher-initialised decoder was the only variant whose action loss left the marginal plateau).
    :param max_steps: optional step limit per phase name (tests; a phase stops at whichever comes first).
    :param batch_size: samples per step of the teacher, alignment and main phases.
    :param tokenizer_batch_size: clips of K + 1 frames per tokenizer step.
    :param tokenizer_keep_best: freeze the tokenizer at the weights of its lowest smoothed reconstruction
        loss (about the last 50 steps, looked at every ``TOKENIZER_BEST_EVERY`` steps), not where the
        phase's clock stops it. The quantiser's training has spikes: in a 12,000-episode run the
        reconstruction rose from 0.016 (step 810) to 0.04 by the phase's end at step 1093 and the
        codebook loss from 0.001 to 0.25, and a phase that ends in one freezes a tokenizer no better
        than the mean colour for every later phase.
    :param tokenizer_from: a model zip (saved by ``sft``, GRPO or PPO) whose tokenizer this run freezes
        instead of training its own: the tokenizer phase takes no step and no time. Its share of
        ``minutes`` is not handed to the main phase (pass ``tokenizer_share=0`` for that), so the main
        phase's budget is the one a run that trains its tokenizer gets. For A/B runs: both arms read the
        same tokens, so a quantiser loss spike in one arm's tokenizer phase cannot decide the comparison.
        Another run's ``OUT/tokenizer.zip`` is there as soon as its tokenizer phase ends.
        The zip's tokenizer must be built as this run's (:data:`TOKENIZER_FIELDS`).
    :param tokenizer_lr: AdamW learning rate of the tokenizer phase. Every later phase sees the world only
        through its tokens, so short budgets live or die by it: at 5e-4 a 45 s phase left the
        reconstruction no better than the mean colour (MSE 0.045); 3e-3 with 16 clips reached 0.015 in 75 s.
    :param lr, weight_decay, grad_clip: AdamW and gradient norm clipping.
    :param lr_schedule: learning rate of the main phase over its budget: ``"constant"`` (``lr``
        throughout) or ``"cosine"`` (from ``lr`` down to ``lr * lr_final_ratio`` at the end of the
        phase, by whichever of its wall-clock or step budget runs out first; a function of the run's own
        clock, so ``--resume`` continues on it). Constant by default: in 60-minute `small` runs the
        cosine rate halved UAVFlow SR, because it falls during the phase in which the text-only
        classes are learned; it is meant for budgets past convergence.
    :param lr_final_ratio: the cosine schedule's last rate as a share of ``lr``, in [0, 1].
    :param wm_weight, act_weight: weights of L_wm and L_act in the main phase.
    :param goal_weight: weight of an auxiliary main-phase loss (0: off): a stage-1-only head on the
        world state the action decoder reads predicts where the episode's goal lies from the current
        pose (:func:`~sb3_worldvln.sft.data.demo_goals`; smooth L1). The goal of an object-relative
        instruction depends on where the object stands, so this asks the model for the object's place
        directly, where the actions only hint at it a degree per waypoint. The head is not saved in
        the policy.
    :param language_weight: weight of an auxiliary main-phase loss (0: off) that reads each
        instruction step's class and slots off the text encoder's output
        (:mod:`~sb3_worldvln.sft.language`): it asks the encoder for what the words mean, where the
        action loss accepts any template cue. Stage 1 only; the head is not saved in the policy.
    :param decoder_latents: ``"gt"``, ``"predicted"`` or ``"both"`` (see module docstring).
    :param predicted_grad: L_act on predicted latents back-propagates into the world model.
    :param eval_every_minutes: validation SR every this many minutes of main-phase training (0: never).
    :param eval_episodes: validation episodes per evaluation (class-balanced prefix of the split).
    :param final_eval_episodes: episodes of the last evaluation, at the end (0: none).
    :param checkpoint_minutes: checkpoint period, minutes.
    :param snapshot_minutes: training minutes (all phases, evaluation excluded) at which a copy of the
        policy is saved as ``model_{m}min.zip`` (e.g. ``(10, 30, 60)`` in a 120-minute run: one run gives
        a learning curve). A mark the run reaches before its main phase is saved at the first main step.
    :param average_from_minutes: training minutes (the clock of ``snapshot_minutes``) from which the
        main phase keeps a uniform running mean of the policy weights, one sample every
        ``average_every`` main steps (stochastic weight averaging, Izmailov et al. 2018; None: off).
        Every model saved once it holds a sample (snapshots, ``model.zip``, the model returned) carries
        the averaged weights, and the run's own weights go next to it as ``<name>_raw.zip``. Stage 1's
        SR swings by several points between snapshots 15 minutes apart; the mean of one run's last four
        snapshots scored at or above each of them (docs/training.md, "Averaging the snapshots").
    :param average_every: main steps between samples of the weight average.
    :param log_every: steps between tensorboard / progress-bar updates.
    :param seed: torch and batch sampling seed.
    :param device: where the run trains: ``"auto"`` (CUDA when available, else the CPU), ``"cpu"``,
        ``"cuda"`` or ``"cuda:N"``; under torchrun a ``"cuda"`` without an index is GPU ``LOCAL_RANK``.
        ``"auto"`` as SB3's algorithms have it: a machine without CUDA runs on the CPU, bit for bit as
        before the option existed, and one with CUDA no longer leaves its GPU idle.
    """

    preset: str = field(default="small", metadata={"choices": PRESETS})
    model_overrides: dict = field(default_factory=dict)
    minutes: float = 10.0
    tokenizer_share: float = 0.25
    teacher_share: float = 0.08
    align_share: float = 0.04
    min_main_steps: int = 100
    teacher: bool = True
    max_steps: dict = field(default_factory=dict)
    batch_size: int = 32
    tokenizer_batch_size: int = 16
    tokenizer_keep_best: bool = True
    tokenizer_from: str | None = None
    tokenizer_lr: float = 3e-3
    lr: float = 2e-3
    lr_schedule: str = field(default="constant", metadata={"choices": LR_SCHEDULES})
    lr_final_ratio: float = 0.1
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    wm_weight: float = 1.0
    act_weight: float = 1.0
    goal_weight: float = 0.0
    language_weight: float = 0.0
    decoder_latents: str = field(default="predicted", metadata={"choices": DECODER_LATENTS})
    predicted_grad: bool = True
    eval_every_minutes: float = 0.0
    eval_episodes: int = 40
    final_eval_episodes: int = 0
    checkpoint_minutes: float = 5.0
    snapshot_minutes: tuple[float, ...] = ()
    average_from_minutes: float | None = None
    average_every: int = 25
    log_every: int = 10
    seed: int = 0
    device: str = "auto"

    def __post_init__(self) -> None:
        if not self.minutes > 0:
            raise ValueError(f"minutes={self.minutes} must be > 0")
        shares = self.tokenizer_share + (self.teacher_share + self.align_share if self.teacher else 0)
        for name in ("tokenizer_share", "teacher_share", "align_share"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} is out of range; valid: [0, 1)")
        if shares >= 1:
            raise ValueError(f"phase shares sum to {shares:.2f}; they must leave the main phase a share (< 1)")
        unknown = set(self.max_steps) - set(PHASES)
        if unknown:
            raise ValueError(f"max_steps names unknown phases {sorted(unknown)}; valid: {PHASES}")
        if self.decoder_latents not in DECODER_LATENTS:
            raise ValueError(f"decoder_latents={self.decoder_latents!r} is not valid; choose one of {DECODER_LATENTS}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule={self.lr_schedule!r} is not valid; choose one of {LR_SCHEDULES}")
        if not 0 <= self.lr_final_ratio <= 1:
            raise ValueError(f"lr_final_ratio={self.lr_final_ratio} is out of range; valid: [0, 1]")
        for name in ("batch_size", "tokenizer_batch_size", "log_every", "average_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.min_main_steps < 0:
            raise ValueError(f"min_main_steps={self.min_main_steps} must be >= 0")
        for name in ("lr", "tokenizer_lr", "grad_clip", "checkpoint_minutes"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)} must be > 0")
        for name in ("weight_decay", "wm_weight", "act_weight", "goal_weight", "language_weight",
                     "eval_every_minutes"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0")
        marks = self.snapshot_minutes = tuple(float(m) for m in self.snapshot_minutes)
        if any(not m > 0 for m in marks) or list(marks) != sorted(set(marks)):
            raise ValueError(f"snapshot_minutes={self.snapshot_minutes} must be positive and strictly increasing")
        if self.average_from_minutes is not None and not self.average_from_minutes >= 0:
            raise ValueError(f"average_from_minutes={self.average_from_minutes} must be >= 0 (None: no averaging)")
        if self.tokenizer_from is not None:
            self.tokenizer_from = os.fspath(self.tokenizer_from)
            if not os.path.isfile(self.tokenizer_from):
                raise ValueError(f"tokenizer_from={self.tokenizer_from!r} is not a file; pass a model zip")
        for name in ("eval_episodes", "final_eval_episodes"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0")

    def phase_seconds(self, phase: str) -> float:
        total = self.minutes * 60
        if phase == "tokenizer":
            return self.tokenizer_share * total
        if phase in ("teacher", "align"):
            return getattr(self, f"{phase}_share") * total if self.teacher else 0.0
        if phase == "cache":
            return float("inf")
        used = sum(self.phase_seconds(p) for p in ("tokenizer", "teacher", "align"))
        return total - used

    def main_lr(self, progress: float) -> float:
        """Learning rate of the main phase after ``progress`` (0 to 1) of its budget."""
        if self.lr_schedule == "constant":
            return self.lr
        progress = min(max(progress, 0.0), 1.0)
        return self.lr * (self.lr_final_ratio + (1 - self.lr_final_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))
