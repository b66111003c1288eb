"""Helpers shared by the benchmarks: timing, table printing, JSON records."""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable, Sequence

from sb3_worldvln.errors import UsageError
from sb3_worldvln.io import atomic_write_text


def positive_int(text: str) -> int:
    """argparse type of a count that must be >= 1 (a bad one is argparse's one-line error, exit 2)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer >= 1")
    return value


def best_rate(fn: Callable[[], int], min_time_s: float = 0.5, repeats: int = 3) -> float:
    """Items per second of ``fn`` (which returns how many items it processed), best of ``repeats``.

    Each repeat runs ``fn`` until at least ``min_time_s`` has passed. Best-of is used because this
    machine is shared: slow outliers are interference, not the code.
    """
    fn()  # warm-up (JIT compilation, caches)
    best = 0.0
    for _ in range(repeats):
        items = 0
        start = time.perf_counter()
        while True:
            items += fn()
            elapsed = time.perf_counter() - start
            if elapsed >= min_time_s:
                break
        best = max(best, items / elapsed)
    return best


def print_table(records: Sequence[dict], columns: Sequence[str]) -> None:
    rows = [[_fmt(r.get(c)) for c in columns] for r in records]
    widths = [max(len(c), *(len(row[i]) for row in rows)) for i, c in enumerate(columns)]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    for row in rows:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths)))


def write_json(path: str | None, records: Sequence[dict] | dict) -> None:
    """Write ``records`` (a list of records, or one report dict) atomically: a crash never leaves a
    half-written file. No path: nothing is written."""
    if not path:
        return
    atomic_write_text(path, json.dumps(records if isinstance(records, dict) else list(records), indent=2))
    print(f"wrote {path}")


def _fmt(value) -> str:
    if isinstance(value, float):
        # Small settings such as a KL coefficient of 0.04 would read 0.0 at one decimal.
        return f"{value:.2g}" if 0 < abs(value) < 0.1 else f"{value:,.1f}"
    if isinstance(value, (list, tuple)):
        return "x".join(str(v) for v in value)
    return str(value)


def preset_names(text: str) -> list[str]:
    """``--presets``: comma-separated model preset names.

    :raises UsageError: a name that is not a preset (one line naming the valid ones).
    """
    from sb3_worldvln.model.config import PRESETS

    presets = [p for p in text.split(",") if p]
    unknown = sorted(set(presets) - set(PRESETS))
    if unknown or not presets:
        raise UsageError(f"--presets {unknown or text!r} are not presets; valid: {sorted(PRESETS)}")
    return presets


def machine_setup(load_before: tuple[float, float, float]) -> dict:
    """What a distributed benchmark records about the machine: CPU, cores, torch, and the load average
    before and after (the machine may be shared: the load says how contended its cores were)."""
    import torch

    return {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "torch": torch.__version__,
            "load_average_1_5_15_before": load_before, "load_average_1_5_15_after": os.getloadavg()}
