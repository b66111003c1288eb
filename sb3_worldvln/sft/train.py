"""Stage 1 of WorldVLN: supervised pretraining from oracle demonstrations.

Phases, each with a wall-clock budget (a share of ``minutes``) and optionally a step limit:

1. ``tokenizer``: the video tokenizer on demonstration clips (reconstruction + commitment +
   codebook losses), then frozen at its best smoothed reconstruction (``tokenizer_keep_best``) and
   saved as ``tokenizer.zip`` (a model zip whose only trained part is that tokenizer, so a second run
   can borrow it while this one goes on); or another model's tokenizer, loaded and frozen
   (``tokenizer_from``).
2. ``cache``: every demonstration video encoded once (:class:`~sb3_worldvln.sft.data.TokenCache`), so
   the later phases never run the image encoder.
3. ``teacher`` (on by default, the paper's appendix): a :class:`VideoActionTeacher` on raw frames ->
   expert actions; then ``align``: the action decoder's embedding regressed onto the teacher's tokens, and
   the teacher's blocks and head copied into the decoder.
4. ``main``: L_wm (teacher-forced next-clip token cross-entropy) + L_act (action decoder,
   HL-Gauss cross-entropy over bins) on the cached tokens. ``decoder_latents`` chooses what the
   decoder reads: the ground-truth latent of the segment (``"gt"``, the paper), the world model's own
   prediction as the policy computes it at inference (``"predicted"``: ``predict_clip`` in
   ``"expected"`` mode from the cached context), or both losses averaged (``"both"``).
   ``predicted_grad`` lets L_act on the predicted latent train the world model and text encoder too.

Demonstrations collected with DAgger-style noise hold perturbed segments: phases 3 and 4 draw only the
labelled samples, and L_wm skips the clips a perturbed segment rendered (they stay in the context).

The trained modules live in an SB3 ``PPO(WorldVLNPolicy, ...)`` model from the start, so the result
is a zip that ``PPO.load``, ``GRPO.load`` and ``GRPO(...).set_parameters`` read. Checkpoints
(``checkpoint.pt``: phase, step, elapsed time, weights, optimizer states) are written atomically every
``checkpoint_minutes`` and at the end of every phase; ``resume=True`` continues from it.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import resource
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sb3_worldvln.average import WeightAverage
from sb3_worldvln.io import atomic_save_model, atomic_write_bytes, atomic_write_text
from sb3_worldvln.model.action_decoder import VideoActionTeacher, alignment_loss
from sb3_worldvln.model.config import WorldVLNConfig
from sb3_worldvln.model.tokenizer import tokenizer_differences
from sb3_worldvln.model.world_model import token_loss
from sb3_worldvln.sft.data import GOAL_VALUES, DemoData, TokenCache, demo_goals
from sb3_worldvln.sft.language import LanguageHead, demo_language_labels

PHASES = ("tokenizer", "cache", "teacher", "align", "main")
PLAN_AFTER_STEPS = 3  # main steps timed before the plan's step estimate (the first ones warm up)
DECODER_LATENTS = ("gt", "predicted", "both")
LR_SCHEDULES = ("constant", "cosine")
CHECKPOINT = "checkpoint.pt"
TOKENIZER_BEST_EVERY = 25  # steps between looks at the smoothed reconstruction; the first at step 50
MODEL_ZIP = "model.zip"
TOKENIZER_ZIP = "tokenizer.zip"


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
    """

    preset: str = "small"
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
    lr_schedule: str = "constant"
    lr_final_ratio: float = 0.1
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    wm_weight: float = 1.0
    act_weight: float = 1.0
    goal_weight: float = 0.0
    language_weight: float = 0.0
    decoder_latents: str = "predicted"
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


def build_model(env_config: dict, preset: str, model_overrides: dict | None = None, seed: int = 0):
    """An SB3 ``PPO(WorldVLNPolicy, ...)`` sized by the demonstrations' env (one batched sub-env)."""
    from stable_baselines3 import PPO

    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.policy import WorldVLNPolicy

    env = AerialVLNVecEnv(1, **env_config)
    model = PPO(WorldVLNPolicy, env, n_steps=16, batch_size=16, seed=seed, device="cpu",
                policy_kwargs=dict(preset=preset, **(model_overrides or {})))
    model.policy_kwargs = {**model.policy_kwargs, **model.policy.resolved_kwargs()}  # a self-contained zip
    return model


def smoothed_loss(average: float | None, value: float) -> float:
    """The running average of a phase's loss after one more step's ``value`` (about the last 50
    steps): what the reports show and the tokenizer's keep-best compares."""
    return value if average is None else 0.98 * average + 0.02 * value


def tokenizer_weights(path: str, config: WorldVLNConfig) -> dict[str, torch.Tensor]:
    """The tokenizer state dict of the model zip at ``path`` (any zip :func:`load_model` reads).

    :param config: the model the tokenizer is for.
    :raises ValueError: if the zip's tokenizer was built with other :data:`TOKENIZER_FIELDS`.
    """
    from sb3_worldvln.checkpoints import load_model

    source = load_model(path).policy
    differences = tokenizer_differences(source.config, config)
    if differences:
        listed = ", ".join(f"{name}={theirs!r} (this run: {ours!r})" for name, (theirs, ours) in differences.items())
        raise ValueError(f"tokenizer_from={path!r}: its tokenizer was built with {listed}; "
                         "its tokenizer fits only a model built with the same values")
    return source.extractor.tokenizer.state_dict()


class Trainer:
    """Runs the stage-1 phases on one demonstration folder, writing everything under ``out_dir``.

    :param data: the demonstrations (:class:`DemoData`).
    :param out_dir: checkpoints, token cache, tensorboard logs (``tb/``), ``tokenizer.zip``, ``model.zip``,
        ``history.json``.
    """

    def __init__(self, data: DemoData, out_dir: str | os.PathLike, config: SFTConfig, progress: bool = True) -> None:
        self.data, self.out_dir, self.config, self.progress = data, os.fspath(out_dir), config, progress
        os.makedirs(self.out_dir, exist_ok=True)
        torch.manual_seed(config.seed)
        env_config = {k: v for k, v in data.env_config.items()}
        self.model = build_model(env_config, config.preset, config.model_overrides, config.seed)
        self.policy = self.model.policy
        self.policy.set_training_mode(True)
        extractor = self.policy.extractor
        self.tokenizer, self.text_encoder, self.world_model = (
            extractor.tokenizer, extractor.text_encoder, extractor.world_model)
        self.decoder = self.policy.action_decoder
        self.mconfig = self.policy.config
        self.teacher = VideoActionTeacher(self.mconfig)
        self.goal_head, self.goals = None, None
        if config.goal_weight:
            width = self.mconfig.wm_width
            self.goal_head = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(), nn.Linear(2 * width, GOAL_VALUES))
            self.goals = torch.from_numpy(demo_goals(data))
        self.language_head, self.language_labels = None, None
        if config.language_weight:
            self.language_head = LanguageHead(self.mconfig.text_width)
            spec = data.manifest["spec"]
            self.language_labels = demo_language_labels(spec["suite"], spec["split"], data.episode_ids)
        self.rng = np.random.default_rng(config.seed)
        self.state = {"phase": PHASES[0], "step": 0, "elapsed": 0.0, "total_steps": 0, "samples": 0,
                      "train_seconds": 0.0, "history": [], "phase_stats": {}}
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        # The tokenizer phase's best weights so far: {"step", "reconstruction" (smoothed), "weights"}.
        self.best_tokenizer: dict | None = None
        self.cache: TokenCache | None = None
        self.perturbed_rows: torch.Tensor | None = None  # (N_lat,) bool, set with the cache
        self.weight_average = WeightAverage()  # of the main phase's policy weights, if averaging is on
        self.writer = None
        self.k_lat = self.mconfig.clip_latent_frames

    # ------------------------------------------------------------------------------ checkpoints
    def _optimizer(self, phase: str) -> torch.optim.Optimizer:
        if phase not in self.optimizers:
            params = {
                "tokenizer": lambda: self.tokenizer.parameters(),
                "teacher": lambda: self.teacher.parameters(),
                "align": lambda: [p for n in ("embed_conv", "upsample", "project")
                                  for p in getattr(self.decoder, n).parameters()],
                "main": lambda: [p for m in (self.text_encoder, self.world_model, self.decoder, self.goal_head,
                                             self.language_head) if m is not None for p in m.parameters()],
            }[phase]()
            lr = self.config.tokenizer_lr if phase == "tokenizer" else self.config.lr
            self.optimizers[phase] = torch.optim.AdamW(params, lr=lr, weight_decay=self.config.weight_decay)
        return self.optimizers[phase]

    def save_checkpoint(self) -> None:
        payload = {
            "state": self.state,
            "config": asdict(self.config),
            "policy": self.policy.state_dict(),
            "teacher": self.teacher.state_dict(),
            "goal_head": None if self.goal_head is None else self.goal_head.state_dict(),
            "language_head": None if self.language_head is None else self.language_head.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "best_tokenizer": self.best_tokenizer,
            "weight_average": self.weight_average.state_dict(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
        }
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        atomic_write_bytes(os.path.join(self.out_dir, CHECKPOINT), buffer.getvalue())
        self._last_checkpoint = time.perf_counter()

    def load_checkpoint(self) -> bool:
        """Restore the last checkpoint of ``out_dir``; False if there is none."""
        path = os.path.join(self.out_dir, CHECKPOINT)
        if not os.path.exists(path):
            return False
        payload = torch.load(path, map_location="cpu", weights_only=False)
        self.state = payload["state"]
        self.policy.load_state_dict(payload["policy"])
        self.teacher.load_state_dict(payload["teacher"])
        if self.goal_head is not None:
            self.goal_head.load_state_dict(payload["goal_head"])
        if self.language_head is not None:
            self.language_head.load_state_dict(payload["language_head"])
        self.best_tokenizer = payload.get("best_tokenizer")  # absent from checkpoints of older versions
        if payload.get("weight_average"):
            self.weight_average.load_state_dict(payload["weight_average"])
        for name, opt_state in payload["optimizers"].items():
            self._optimizer(name).load_state_dict(opt_state)
        self.rng.bit_generator.state = payload["rng"]
        torch.set_rng_state(payload["torch_rng"])
        return True

    # ------------------------------------------------------------------------------------ run
    def run(self, resume: bool = False):
        """Run (or continue) every phase; returns the SB3 model, also saved as ``model.zip``."""
        from torch.utils.tensorboard import SummaryWriter

        if resume:
            self.load_checkpoint()
        if self.state["phase"] == "done":
            # A finished run continues its main phase: with a larger budget it trains on, else it only
            # evaluates and saves again. The main phase's step and elapsed time are still in the state.
            self.state["phase"] = "main"
        self.writer = SummaryWriter(os.path.join(self.out_dir, "tb"))
        self._last_checkpoint = time.perf_counter()
        try:
            for phase in PHASES[PHASES.index(self.state["phase"]):]:
                if self.state["phase"] != phase:
                    self.state.update(phase=phase, step=0, elapsed=0.0)
                getattr(self, f"_phase_{phase}")()
                self.state["phase_stats"][phase] = {"steps": self.state["step"], "seconds": self.state["elapsed"]}
                self.save_checkpoint()
            self.state["phase"] = "done"
            self._final()
        finally:
            self.writer.close()
        if self.weight_average.count:
            self.policy.load_state_dict(self.weight_average.mean(self.policy.state_dict()))
        return self.model

    def _loop(self, phase: str, step_fn, samples_per_step: int, on_step=None) -> None:
        """Run ``step_fn() -> dict of floats`` until the phase's time or step budget is spent."""
        from tqdm.auto import tqdm

        budget = self.config.phase_seconds(phase)
        max_steps = self.config.max_steps.get(phase)
        floor, plan_at = 0, None
        if phase == "main":
            # A loaded machine can spend the main phase's whole budget encoding the demonstrations: the
            # floor of steps still trains the policy, and the plan below says what the clock allows.
            floor = self.config.min_main_steps if max_steps is None else min(self.config.min_main_steps, max_steps)
            cache_seconds = self.state["phase_stats"].get("cache", {}).get("seconds", 0.0)
            planned, budget = budget, budget - cache_seconds
            if self.state["step"] == 0 and budget <= 0 and floor > 0:
                self._plan_line(planned, cache_seconds, floor)
            elif self.state["step"] == 0:
                plan_at = PLAN_AFTER_STEPS
        if (budget <= 0 and self.state["step"] >= floor) or max_steps == 0:
            return
        bar = tqdm(desc=phase, unit="step", initial=self.state["step"], total=max_steps, disable=not self.progress)
        while ((self.state["elapsed"] < budget or self.state["step"] < floor)
               and (max_steps is None or self.state["step"] < max_steps)):
            if phase == "main":
                progress = self.state["elapsed"] / budget if budget > 0 else 1.0
                if max_steps:
                    progress = max(progress, self.state["step"] / max_steps)
                for group in self._optimizer("main").param_groups:
                    group["lr"] = self.config.main_lr(progress)
            t0 = time.perf_counter()
            scalars = step_fn()
            dt = time.perf_counter() - t0
            ema = self.state.setdefault("loss_ema", {}).setdefault(phase, {})
            for key, value in scalars.items():
                ema[key] = smoothed_loss(ema.get(key), value)
            self.state["elapsed"] += dt
            self.state["train_seconds"] += dt
            self.state["step"] += 1
            self.state["total_steps"] += 1
            self.state["samples"] += samples_per_step
            if self.state["step"] % self.config.log_every == 0 or self.state["step"] == 1:
                for key, value in scalars.items():
                    self.writer.add_scalar(f"{phase}/{key}", value, self.state["total_steps"])
                self.writer.add_scalar(f"{phase}/samples_per_s", samples_per_step / dt, self.state["total_steps"])
                self.writer.add_scalar(f"{phase}/lr", self._optimizer(phase).param_groups[0]["lr"],
                                       self.state["total_steps"])
                bar.set_postfix({k: f"{v:.3f}" for k, v in scalars.items()})
            bar.update(1)
            if self.state["step"] == plan_at:
                self._plan_line(planned, cache_seconds, floor, self.state["elapsed"] / plan_at)
            if on_step is not None:
                on_step()
            if time.perf_counter() - self._last_checkpoint > self.config.checkpoint_minutes * 60:
                self.save_checkpoint()
        bar.close()

    def _plan_line(self, planned: float, cache_seconds: float, floor: int,
                   seconds_per_step: float | None = None) -> None:
        """Print the main phase's plan: seconds left after the token cache and the steps they buy at the
        measured ``seconds_per_step`` (None: no time is left), or, when that is below the floor, that
        this machine is too slow for the planned budget and by how much the floor overruns it."""
        left = planned - cache_seconds
        line = (f"[sft] main phase: {max(left, 0):.0f} s of its planned {planned:.0f} s left after caching the "
                f"tokens ({cache_seconds:.0f} s)")
        steps = 0 if seconds_per_step is None else int(left / seconds_per_step)
        if seconds_per_step is not None:
            line += f", about {steps} steps at {seconds_per_step:.2f} s/step"
        if steps < floor:
            overrun = "" if seconds_per_step is None else f", about {(floor - steps) * seconds_per_step:.0f} s over"
            line += (f": this machine is too slow for the planned {self.config.minutes:g}-minute budget; the main "
                     f"phase runs its floor of {floor} steps{overrun} (pass more minutes for the planned run)")
        print(line, flush=True)

    def _step(self, phase: str, loss: torch.Tensor, params) -> None:
        opt = self._optimizer(phase)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(list(params), self.config.grad_clip)
        opt.step()

    def _sample(self, n: int | None = None, labelled: bool = True) -> np.ndarray:
        """Random sample indices: of labelled samples (the default; see :class:`DemoData`), or of all
        (the tokenizer learns to encode every frame, perturbed ones included)."""
        n = n or self.config.batch_size
        if not labelled:
            return self.rng.integers(0, len(self.data), n)
        return self.data.labelled[self.rng.integers(0, len(self.data.labelled), n)]

    # ---------------------------------------------------------------------------------- phases
    def _phase_tokenizer(self) -> None:
        if self.config.tokenizer_from is not None:
            self.tokenizer.load_state_dict(tokenizer_weights(self.config.tokenizer_from, self.mconfig))
            self.tokenizer.requires_grad_(False)
            return
        self.tokenizer.requires_grad_(True)
        try:
            batch = self.config.tokenizer_batch_size
            self._loop("tokenizer", lambda: self.tokenizer_step(self._sample(batch, labelled=False)), batch,
                       self._track_best_tokenizer if self.config.tokenizer_keep_best else None)
        finally:
            self.tokenizer.requires_grad_(False)  # frozen from here on, as the paper freezes its VAE
        if self.best_tokenizer is not None:
            self.tokenizer.load_state_dict(self.best_tokenizer["weights"])
            self.state["tokenizer_kept"] = {
                "step": self.best_tokenizer["step"], "reconstruction": self.best_tokenizer["reconstruction"],
                "last_step": self.state["step"],
                "last_reconstruction": self.state["loss_ema"]["tokenizer"]["reconstruction"]}
            self.best_tokenizer = None  # its weights are the tokenizer's now; checkpoints need not carry them
        self.save_model(os.path.join(self.out_dir, TOKENIZER_ZIP))

    def _track_best_tokenizer(self) -> None:
        step = self.state["step"]
        if step < 2 * TOKENIZER_BEST_EVERY or step % TOKENIZER_BEST_EVERY:
            return
        smoothed = self.state["loss_ema"]["tokenizer"]["reconstruction"]
        if self.best_tokenizer is None or smoothed < self.best_tokenizer["reconstruction"]:
            weights = {k: v.detach().clone() for k, v in self.tokenizer.state_dict().items()}
            self.best_tokenizer = {"step": step, "reconstruction": smoothed, "weights": weights}

    def _cache_path(self) -> str:
        return os.path.join(self.out_dir, "tokens.npz")

    def _phase_cache(self) -> None:
        t0 = time.perf_counter()
        self.tokenizer.eval()
        self._set_cache(TokenCache.build(self.tokenizer, self.data, progress=self.progress))
        self.cache.save(self._cache_path())
        self.state["elapsed"] = time.perf_counter() - t0
        self.state["train_seconds"] += self.state["elapsed"]

    def _set_cache(self, cache: TokenCache) -> None:
        self.cache = cache
        self.perturbed_rows = cache.perturbed_rows(self.data, self.k_lat) if self.data.perturbed.any() else None

    def _ensure_cache(self) -> TokenCache:
        if self.cache is None:
            self._set_cache(TokenCache.load(self._cache_path()))
        return self.cache

    def _scored_clips(self, index: np.ndarray) -> torch.Tensor | None:
        """(B, n_clips - 1) bool: the predicted clips of samples ``index`` that L_wm scores, those no
        perturbed segment rendered (None when the demonstrations hold no perturbed segment)."""
        if self.perturbed_rows is None:
            return None
        flags = self.perturbed_rows[self.cache.sample_latents[torch.as_tensor(index)]]
        return torch.stack([~clip.any(1) for clip in self.policy.extractor.split_clips(flags)[1:]], 1)

    def _phase_teacher(self) -> None:
        self._loop("teacher", lambda: self.teacher_step(self._sample()), self.config.batch_size)

    def _phase_align(self) -> None:
        if not self.config.teacher:
            return
        self._loop("align", lambda: self.align_step(self._sample()), self.config.batch_size)
        self.decoder.load_teacher_backbone(self.teacher)

    def _phase_main(self) -> None:
        every = self.config.eval_every_minutes * 60

        average_from = self.config.average_from_minutes

        def on_step():
            if (average_from is not None and self.state["train_seconds"] >= average_from * 60
                    and self.state["step"] % self.config.average_every == 0):
                self.weight_average.add(self.policy.state_dict())
            if every and self.state["elapsed"] >= self.state.setdefault("next_eval", every):
                self.state["next_eval"] += every
                self.evaluate(self.config.eval_episodes)
            marks = self.config.snapshot_minutes
            done = self.state.setdefault("snapshots", [])
            while len(done) < len(marks) and self.state["train_seconds"] >= marks[len(done)] * 60:
                self.save_model(snapshot_path(self.out_dir, marks[len(done)]))
                done.append({"minutes": marks[len(done)], "total_steps": self.state["total_steps"],
                             "main_steps": self.state["step"]})

        self._loop("main", lambda: self.main_step(self._sample()), self.config.batch_size, on_step)

    # ------------------------------------------------------------------------------ one step each
    def tokenizer_step(self, index: np.ndarray) -> dict[str, float]:
        """One tokenizer update on the K + 1 frame clips of samples ``index`` (the tokenizer must
        require gradients, as in the tokenizer phase)."""
        losses = self.tokenizer.losses(torch.from_numpy(self.data.segment_frames(index)))
        self._step("tokenizer", losses["loss"], self.tokenizer.parameters())
        return {k: float(v.detach()) for k, v in losses.items()}

    def teacher_step(self, index: np.ndarray) -> dict[str, float]:
        """One teacher update: raw frames of samples ``index`` -> their expert actions."""
        frames = torch.from_numpy(self.data.segment_frames(index))
        loss = self.teacher.action_loss(self.teacher(frames), torch.from_numpy(self.data.expert_action[index]))
        self._step("teacher", loss, self.teacher.parameters())
        return {"loss": float(loss.detach())}

    def align_step(self, index: np.ndarray) -> dict[str, float]:
        """One update of the decoder's embedding towards the teacher's tokens (ground-truth latents)."""
        with torch.no_grad():
            target = self.teacher.embed(torch.from_numpy(self.data.segment_frames(index)))
            latents = self.tokenizer.embed(self._ensure_cache().batch(index))
        tokens = self.decoder.embed(latents[:, -self.k_lat - 1 : -self.k_lat], latents[:, -self.k_lat :])
        loss = alignment_loss(tokens, target)
        self._step("align", loss, self._optimizer("align").param_groups[0]["params"])
        return {"loss": float(loss.detach())}

    def main_step(self, index: np.ndarray) -> dict[str, float]:
        """One update of text encoder, world model and decoder on L_wm + L_act of samples ``index``."""
        losses = self.main_losses(index)
        self._step("main", losses["loss"], self._optimizer("main").param_groups[0]["params"])
        return {k: float(v.detach()) for k, v in losses.items()}

    def main_losses(self, index: np.ndarray) -> dict[str, torch.Tensor]:
        """L_wm and L_act of samples ``index`` from the cached tokens; ``loss`` is their weighted sum."""
        cache = self._ensure_cache()
        cfg = self.config
        tokens = cache.batch(index)
        ids = torch.from_numpy(self.data.instruction[index])
        used = int((ids != 0).any(0).nonzero().max()) + 1 if bool((ids != 0).any()) else 1
        text, mask = self.text_encoder(ids[:, :used])
        state = torch.from_numpy(self.data.state[index]) if self.mconfig.state_dim else None
        split = self.policy.extractor.split_clips
        clips = [list(c) for c in zip(*(split(t) for t in tokens))]
        frames = None  # the observed clips' newest frames, which only a frame stem reads
        if self.mconfig.frame_stem_downsample:
            frames = self.policy.extractor.clip_end_frames(torch.from_numpy(self.data.observation_frames(index)))
        quantizer = self.tokenizer.quantizer
        direct = self.mconfig.direct_mapping
        with torch.no_grad():
            latents = self.tokenizer.embed(tokens)  # (B, T_lat, C, h, w) ground-truth quantised latents
        last, target = latents[:, -self.k_lat - 1 : -self.k_lat], latents[:, -self.k_lat :]
        actions = torch.from_numpy(self.data.expert_action[index])
        act_terms = []
        if direct:
            out = {"wm": torch.zeros(())}
        else:
            # One pass gives L_wm and the world state the decoder reads beside the ground-truth latent.
            forced = self.world_model.teacher_forced(text, mask, state, clips, quantizer, frames)
            out = {"wm": token_loss(forced.logits, clips, self._scored_clips(index))}
            if cfg.decoder_latents in ("gt", "both"):
                out["act_gt"] = self.decoder.action_loss(self.decoder(last, target, forced.world_state), actions)
                act_terms.append(out["act_gt"])
        if cfg.decoder_latents in ("predicted", "both") or direct:
            with torch.set_grad_enabled(cfg.predicted_grad or direct):
                if direct:
                    context = self.world_model.context(text, mask, state, split(latents[:, : -self.k_lat]), frames)
                    pred = self.world_model.hold_clip(context, last)
                else:  # what the policy decodes at inference, from the context cache of the same pass
                    pred = self.world_model.predict_clip(forced.context, quantizer, "expected")
            out["act_pred"] = self.decoder.action_loss(self.decoder(last, pred.latent, pred.world_state), actions)
            act_terms.append(out["act_pred"])
        out["act"] = sum(act_terms) / len(act_terms)
        out["loss"] = cfg.wm_weight * out["wm"] + cfg.act_weight * out["act"]
        if self.goal_head is not None:  # from the world state the decoder reads at inference
            world_state = pred.world_state if "act_pred" in out else forced.world_state
            out["goal"] = F.smooth_l1_loss(self.goal_head(world_state), self.goals[torch.as_tensor(index)])
            out["loss"] = out["loss"] + cfg.goal_weight * out["goal"]
        if self.language_head is not None:
            episodes = torch.as_tensor(self.data.sample_episode[index])
            out["language"] = self.language_head.loss(text, mask, *(t[episodes] for t in self.language_labels))
            out["loss"] = out["loss"] + cfg.language_weight * out["language"]
        return out

    # ---------------------------------------------------------------------------------- output
    def evaluate(self, episodes: int, split: str = "val") -> dict:
        """Success rate of the current policy on ``episodes`` episodes of ``split`` (logged)."""
        from sb3_worldvln.evaluation import SB3Policy, evaluate

        self.policy.set_training_mode(False)
        env_config = {k: v for k, v in self.data.env_config.items() if k != "suite"}
        t0 = time.perf_counter()
        result = evaluate(SB3Policy(self.model), self.data.env_config["suite"], split, episodes=episodes,
                          progress=False, **env_config)
        self.policy.set_training_mode(True)
        summary = result.summary()
        record = {"total_steps": self.state["total_steps"], "train_seconds": self.state["train_seconds"],
                  "split": split, "episodes": episodes, "sr": summary["sr"], "ne": summary["ne"],
                  "classes": {c: v["sr"] for c, v in summary["classes"].items()},
                  "eval_seconds": time.perf_counter() - t0}
        self.state["history"].append(record)
        self.writer.add_scalar(f"eval/{split}_sr", summary["sr"], self.state["total_steps"])
        self.writer.add_scalar(f"eval/{split}_ne", summary["ne"], self.state["total_steps"])
        if self.progress:
            print(f"[sft] {split} SR {summary['sr']:.1f}% NE {summary['ne']:.2f} m after "
                  f"{self.state['train_seconds'] / 60:.1f} min, {self.state['total_steps']} steps", flush=True)
        return record

    def save_model(self, path: str) -> None:
        """Write the SB3 model zip atomically (a crash never leaves a truncated zip). Once the weight
        average holds a sample, ``path`` gets the averaged weights and :func:`raw_path` the run's own."""
        self.policy.set_training_mode(False)
        if self.weight_average.count:
            atomic_save_model(self.model, raw_path(path))
        with self._averaged_weights():
            atomic_save_model(self.model, path)
        self.policy.set_training_mode(self.state["phase"] != "done")

    @contextlib.contextmanager
    def _averaged_weights(self):
        """The policy holds the weight average inside the block (if it has a sample), its own after."""
        if not self.weight_average.count:
            yield
            return
        own = {name: value.clone() for name, value in self.policy.state_dict().items()}
        self.policy.load_state_dict(self.weight_average.mean(own))
        try:
            yield
        finally:
            self.policy.load_state_dict(own)

    def _final(self) -> None:
        if self.config.final_eval_episodes:
            with self._averaged_weights():  # the final evaluation scores the model the run saves
                self.evaluate(self.config.final_eval_episodes)
        self.save_checkpoint()
        self.save_model(os.path.join(self.out_dir, MODEL_ZIP))
        main = self.state["phase_stats"].get("main", {})
        report = {
            "config": asdict(self.config),
            "env_config": self.data.env_config,
            "demonstrations": {"episodes": int(len(self.data.episode_ids)), "samples": len(self.data),
                               "labelled": int(len(self.data.labelled))},
            "phases": self.state["phase_stats"],
            "main_samples_per_s": (main.get("steps", 0) * self.config.batch_size / main["seconds"]
                                   if main.get("seconds") else None),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "final_losses": self.state.get("loss_ema", {}),
            "tokenizer_kept": self.state.get("tokenizer_kept"),
            "history": self.state["history"],
            "snapshots": self.state.get("snapshots", []),
            "weight_average_samples": self.weight_average.count,
        }
        atomic_write_text(os.path.join(self.out_dir, "history.json"), json.dumps(report, indent=1))
        self.report = report


def snapshot_path(out_dir: str | os.PathLike, minutes: float) -> str:
    """Where the snapshot taken after ``minutes`` of training lives: ``OUT/model_{minutes:g}min.zip``."""
    return os.path.join(os.fspath(out_dir), f"model_{minutes:g}min.zip")


def raw_path(path: str | os.PathLike) -> str:
    """Where :meth:`Trainer.save_model` puts the run's own weights when ``path`` gets the weight average:
    ``model.zip`` -> ``model_raw.zip``."""
    root, ext = os.path.splitext(os.fspath(path))
    return f"{root}_raw{ext}"


def supervised_pretrain(
    demos: str | os.PathLike,
    out_dir: str | os.PathLike,
    config: SFTConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    **config_kwargs,
):
    """Stage 1 on the demonstrations in ``demos``; returns the trained SB3 model (``out_dir/model.zip``).

    :param config: an :class:`SFTConfig`, or its fields as keyword arguments.
    :param resume: continue from ``out_dir/checkpoint.pt`` (phase, step, weights, optimizers).
    """
    if config is None:
        config = SFTConfig(**config_kwargs)
    elif config_kwargs:
        raise ValueError("pass either config or its fields, not both")
    trainer = Trainer(DemoData(demos), out_dir, config, progress)
    return trainer.run(resume=resume)
