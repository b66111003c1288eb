"""Step hooks of the stage-1 trainer: small objects it calls at fixed points of a run.

The points, in the order of a run (each method does nothing by default)::

    on_run_start
      per phase:  on_loop_start -> on_step ... -> on_loop_end   (only when the phase takes steps)
                  on_evaluation                                  (whenever the trainer evaluates)
                  on_phase_end
    on_run_end                                                   (after the final evaluation)
    close                                                        (always, also after an error)

Hooks with ``output_only = True`` only produce output (logs, printed lines, checkpoints, snapshots, model
zips): dropping them leaves the training itself unchanged, so a process that must not write (all but one
rank of a data-parallel run) runs the others alone, and writes no file. The others change the run (which
tokenizer weights are kept, what the weight average holds, the evaluation history) and run in every process.
"""

from __future__ import annotations

import json
import os
import time
from typing import TYPE_CHECKING, ClassVar

from sb3_worldvln.io import atomic_write_text
from sb3_worldvln.sft.budget import PhaseBudget, plan_line
from sb3_worldvln.sft.state import BestTokenizer

if TYPE_CHECKING:
    from sb3_worldvln.sft.train import Trainer

TOKENIZER_BEST_EVERY = 25  # steps between looks at the smoothed reconstruction; the first at step 50
CHECKPOINT = "checkpoint.pt"
TOKENS = "tokens.npz"
MODEL_ZIP = "model.zip"
TOKENIZER_ZIP = "tokenizer.zip"
HISTORY = "history.json"


class Hook:
    """Base class: override the points a hook acts at."""

    output_only: ClassVar[bool] = False

    def on_run_start(self, trainer: Trainer) -> None:
        pass

    def on_loop_start(self, trainer: Trainer, budget: PhaseBudget) -> None:
        pass

    def on_step(self, trainer: Trainer, scalars: dict[str, float], seconds: float) -> None:
        """After step ``trainer.state.step`` of phase ``trainer.state.phase`` took ``seconds``."""

    def on_loop_end(self, trainer: Trainer) -> None:
        pass

    def on_evaluation(self, trainer: Trainer, record: dict) -> None:
        pass

    def on_phase_end(self, trainer: Trainer, phase: str) -> None:
        pass

    def on_run_end(self, trainer: Trainer) -> None:
        pass

    def close(self, trainer: Trainer) -> None:
        pass


class KeepBestTokenizer(Hook):
    """With ``tokenizer_keep_best``, freezes the tokenizer at its lowest smoothed reconstruction loss,
    looked at every :data:`TOKENIZER_BEST_EVERY` steps from step 50, not where the phase's clock stops it."""

    def on_step(self, trainer: Trainer, scalars: dict[str, float], seconds: float) -> None:
        state = trainer.state
        looks = state.step >= 2 * TOKENIZER_BEST_EVERY and state.step % TOKENIZER_BEST_EVERY == 0
        if not (trainer.config.tokenizer_keep_best and state.phase == "tokenizer" and looks):
            return
        smoothed = state.loss_ema["tokenizer"]["reconstruction"]
        if state.best_tokenizer is None or smoothed < state.best_tokenizer.reconstruction:
            weights = {k: v.detach().clone() for k, v in trainer.tokenizer.state_dict().items()}
            state.best_tokenizer = BestTokenizer(state.step, smoothed, weights)

    def on_phase_end(self, trainer: Trainer, phase: str) -> None:
        state, best = trainer.state, trainer.state.best_tokenizer
        if phase != "tokenizer" or best is None:
            return
        trainer.tokenizer.load_state_dict(best.weights)
        state.tokenizer_kept = {"step": best.step, "reconstruction": best.reconstruction, "last_step": state.step,
                                "last_reconstruction": state.loss_ema["tokenizer"]["reconstruction"]}
        state.best_tokenizer = None  # its weights are the tokenizer's now; checkpoints need not carry them


class WeightAveraging(Hook):
    """Adds the policy's weights to the running mean every ``average_every`` main steps from
    ``average_from_minutes`` of training on (stochastic weight averaging)."""

    def on_step(self, trainer: Trainer, scalars: dict[str, float], seconds: float) -> None:
        state, config = trainer.state, trainer.config
        if (state.phase == "main" and config.average_from_minutes is not None
                and state.train_seconds >= config.average_from_minutes * 60 and state.step % config.average_every == 0):
            state.weight_average.add(trainer.policy.state_dict())


class PeriodicEvaluation(Hook):
    """Evaluates the policy every ``eval_every_minutes`` of main-phase training."""

    def on_step(self, trainer: Trainer, scalars: dict[str, float], seconds: float) -> None:
        state, every = trainer.state, trainer.config.eval_every_minutes * 60
        if state.phase != "main" or not every:
            return
        if state.next_eval is None:
            state.next_eval = every
        if state.elapsed >= state.next_eval:
            state.next_eval += every
            trainer.evaluate(trainer.config.eval_episodes)


class PlanLine(Hook):
    """Prints the main phase's plan: what the clock allows after the token cache (see
    :func:`~sb3_worldvln.sft.budget.plan_line`)."""

    output_only = True

    def on_loop_start(self, trainer: Trainer, budget: PhaseBudget) -> None:
        self.budget = budget
        if budget.plan_now:
            print(plan_line(budget, trainer.config.minutes), flush=True)

    def on_step(self, trainer: Trainer, scalars: dict[str, float], seconds: float) -> None:
        if trainer.state.step == self.budget.plan_at:
            seconds_per_step = trainer.state.elapsed / self.budget.plan_at
            print(plan_line(self.budget, trainer.config.minutes, seconds_per_step), flush=True)


class Logging(Hook):
    """Tensorboard scalars (``OUT/tb``) every ``log_every`` steps and of every evaluation, a progress bar
    per phase, and a line per evaluation."""

    output_only = True

    def __init__(self, progress: bool = True) -> None:
        self.progress, self.writer, self.bar, self.samples_per_step = progress, None, None, 1

    def on_run_start(self, trainer: Trainer) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(os.path.join(trainer.out_dir, "tb"))

    def on_loop_start(self, trainer: Trainer, budget: PhaseBudget) -> None:
        from tqdm.auto import tqdm

        self.samples_per_step = budget.samples_per_step
        self.bar = tqdm(desc=budget.phase, unit="step", initial=trainer.state.step, total=budget.max_steps,
                        disable=not self.progress)

    def on_step(self, trainer: Trainer, scalars: dict[str, float], seconds: float) -> None:
        state = trainer.state
        if state.step % trainer.config.log_every == 0 or state.step == 1:
            for key, value in scalars.items():
                self.writer.add_scalar(f"{state.phase}/{key}", value, state.total_steps)
            self.writer.add_scalar(f"{state.phase}/samples_per_s", self.samples_per_step / seconds, state.total_steps)
            self.writer.add_scalar(f"{state.phase}/lr", trainer.optimizer(state.phase).param_groups[0]["lr"],
                                   state.total_steps)
            self.bar.set_postfix({k: f"{v:.3f}" for k, v in scalars.items()})
        self.bar.update(1)

    def on_loop_end(self, trainer: Trainer) -> None:
        self.bar.close()

    def on_evaluation(self, trainer: Trainer, record: dict) -> None:
        split = record["split"]
        self.writer.add_scalar(f"eval/{split}_sr", record["sr"], record["total_steps"])
        self.writer.add_scalar(f"eval/{split}_ne", record["ne"], record["total_steps"])
        if self.progress:
            print(f"[sft] {split} SR {record['sr']:.1f}% NE {record['ne']:.2f} m after "
                  f"{record['train_seconds'] / 60:.1f} min, {record['total_steps']} steps", flush=True)

    def close(self, trainer: Trainer) -> None:
        if self.writer is not None:
            self.writer.close()


class Snapshots(Hook):
    """Saves the policy as ``model_{m}min.zip`` once the run has trained ``m`` of ``snapshot_minutes``
    (a mark reached before the main phase is saved at its first step)."""

    output_only = True

    def on_step(self, trainer: Trainer, scalars: dict[str, float], seconds: float) -> None:
        state, marks = trainer.state, trainer.config.snapshot_minutes
        if state.phase != "main":
            return
        while len(state.snapshots) < len(marks) and state.train_seconds >= marks[len(state.snapshots)] * 60:
            minutes = marks[len(state.snapshots)]
            trainer.save_model(snapshot_path(trainer.out_dir, minutes))
            state.snapshots.append({"minutes": minutes, "total_steps": state.total_steps, "main_steps": state.step})


class Checkpoints(Hook):
    """Writes ``checkpoint.pt`` every ``checkpoint_minutes``, at the end of every phase (after the cache
    phase with the token cache, ``tokens.npz``) and at the end of the run."""

    output_only = True

    def on_run_start(self, trainer: Trainer) -> None:
        self.last = time.perf_counter()

    def on_step(self, trainer: Trainer, scalars: dict[str, float], seconds: float) -> None:
        if time.perf_counter() - self.last > trainer.config.checkpoint_minutes * 60:
            self.save(trainer)

    def on_phase_end(self, trainer: Trainer, phase: str) -> None:
        if phase == "cache":  # every rank's tokens, so that a resume at any world size finds its part
            trainer.run_cache.save(os.path.join(trainer.out_dir, TOKENS))
        self.save(trainer)

    def on_run_end(self, trainer: Trainer) -> None:
        self.save(trainer)

    def save(self, trainer: Trainer) -> None:
        trainer.save_checkpoint()
        self.last = time.perf_counter()


class Outputs(Hook):
    """Writes ``tokenizer.zip`` when the tokenizer phase ends (unless the tokenizer came from another
    zip), then ``model.zip`` and the run's report ``history.json`` at the end."""

    output_only = True

    def on_phase_end(self, trainer: Trainer, phase: str) -> None:
        if phase == "tokenizer" and trainer.config.tokenizer_from is None:
            trainer.save_model(os.path.join(trainer.out_dir, TOKENIZER_ZIP))

    def on_run_end(self, trainer: Trainer) -> None:
        trainer.save_model(os.path.join(trainer.out_dir, MODEL_ZIP))
        atomic_write_text(os.path.join(trainer.out_dir, HISTORY), json.dumps(trainer.report, indent=1))


def default_hooks(progress: bool = True) -> list[Hook]:
    """The hooks of a run, in the order they are called at each point."""
    return [Logging(progress), PlanLine(), KeepBestTokenizer(), WeightAveraging(), PeriodicEvaluation(),
            Snapshots(), Checkpoints(), Outputs()]


def snapshot_path(out_dir: str | os.PathLike, minutes: float) -> str:
    """Where the snapshot taken after ``minutes`` of training lives: ``OUT/model_{minutes:g}min.zip``."""
    return os.path.join(os.fspath(out_dir), f"model_{minutes:g}min.zip")

