"""How long a stage-1 phase's step loop runs: its clock and step budget, the main phase's floor of
steps, and the plan line that says what the clock allows. No torch import."""

from __future__ import annotations

from dataclasses import dataclass

from sb3_worldvln.sft.config import SFTConfig

PLAN_AFTER_STEPS = 3  # main steps timed before the plan's step estimate (the first ones warm up)


@dataclass(frozen=True)
class PhaseBudget:
    """One phase's step budget as its loop starts.

    :param phase: the phase's name.
    :param seconds: training seconds of the phase (main: its share less what the token cache took).
    :param max_steps: the phase's step limit, or None.
    :param floor: steps taken even past ``seconds`` (the main phase's ``min_main_steps``; else 0).
    :param samples_per_step: samples of one step (its batch).
    :param planned: the main phase's share before the token cache took its part, seconds.
    :param cache_seconds: what the token cache took, seconds.
    :param plan_now: print the plan line before the first step (no time is left for the main phase).
    :param plan_at: the step after which the plan line is printed with the measured rate, or None.
    """

    phase: str
    seconds: float
    max_steps: int | None
    floor: int
    samples_per_step: int
    planned: float = 0.0
    cache_seconds: float = 0.0
    plan_now: bool = False
    plan_at: int | None = None

    @classmethod
    def of(cls, config: SFTConfig, phase: str, step: int, cache_seconds: float, samples_per_step: int) -> PhaseBudget:
        """The budget of ``phase`` whose loop starts (or resumes) at ``step``; ``cache_seconds``: the
        token cache phase's time."""
        seconds = config.phase_seconds(phase)
        max_steps = config.max_steps.get(phase)
        if phase != "main":
            return cls(phase, seconds, max_steps, 0, samples_per_step)
        # A loaded machine can spend the main phase's whole budget encoding the demonstrations: the
        # floor of steps still trains the policy, and the plan line says what the clock allows.
        floor = config.min_main_steps if max_steps is None else min(config.min_main_steps, max_steps)
        left = seconds - cache_seconds
        plan_now = step == 0 and left <= 0 and floor > 0
        plan_at = PLAN_AFTER_STEPS if step == 0 and not plan_now else None
        return cls(phase, left, max_steps, floor, samples_per_step, seconds, cache_seconds, plan_now, plan_at)

    def runs(self, step: int) -> bool:
        """Whether the loop takes any step from ``step`` on."""
        return not ((self.seconds <= 0 and step >= self.floor) or self.max_steps == 0)

    def continues(self, step: int, elapsed: float) -> bool:
        """Whether another step follows ``step`` steps taken in ``elapsed`` seconds."""
        return ((elapsed < self.seconds or step < self.floor)
                and (self.max_steps is None or step < self.max_steps))

    def progress(self, step: int, elapsed: float) -> float:
        """Share of the budget spent (0 to 1 and past it): by whichever of clock or steps runs out first."""
        progress = elapsed / self.seconds if self.seconds > 0 else 1.0
        if self.max_steps:
            progress = max(progress, step / self.max_steps)
        return progress


def plan_line(budget: PhaseBudget, minutes: float, seconds_per_step: float | None = None) -> str:
    """The main phase's plan: seconds left after the token cache and the steps they buy at the measured
    ``seconds_per_step`` (None: no time is left), or, when that is below the floor, that this machine is
    too slow for the planned ``minutes`` and by how much the floor overruns it."""
    left = budget.planned - budget.cache_seconds
    line = (f"[sft] main phase: {max(left, 0):.0f} s of its planned {budget.planned:.0f} s left after caching the "
            f"tokens ({budget.cache_seconds:.0f} s)")
    steps = 0 if seconds_per_step is None else int(left / seconds_per_step)
    if seconds_per_step is not None:
        line += f", about {steps} steps at {seconds_per_step:.2f} s/step"
    if steps < budget.floor:
        overrun = "" if seconds_per_step is None else f", about {(budget.floor - steps) * seconds_per_step:.0f} s over"
        line += (f": this machine is too slow for the planned {minutes:g}-minute budget; the main "
                 f"phase runs its floor of {budget.floor} steps{overrun} (pass more minutes for the planned run)")
    return line
