"""Flight logs written as they happen, so that a crash loses nothing.

One directory per episode: ``events.jsonl`` (one JSON object per line, flushed and fsync-ed per
record: telemetry, targets, actions, safety events) and ``frames/`` (one PNG per captured frame,
named by segment and waypoint). ``json.loads`` each line to read it back.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


class FlightLog:
    """Episode logs under ``root``: ``root/vehicle<i>/episode<NNNNN>/``.

    :param root: directory (created).
    :param vehicle: index of the vehicle this log belongs to.
    :param fsync: fsync after every record (survives power loss, costs ~ms per record on slow disks).
    """

    def __init__(self, root: str | os.PathLike, vehicle: int = 0, fsync: bool = True) -> None:
        self.root = Path(root) / f"vehicle{vehicle}"
        self.root.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        self._lock = threading.Lock()
        self._file = None
        self.episode_dir: Path | None = None
        self._episode = len(list(self.root.glob("episode*")))

    def start_episode(self, **meta) -> Path:
        """Close the current episode's file and open the next one, recording ``meta`` first."""
        with self._lock:
            if self._file is not None:
                self._file.close()
            self.episode_dir = self.root / f"episode{self._episode:05d}"
            self._episode += 1
            (self.episode_dir / "frames").mkdir(parents=True, exist_ok=True)
            self._file = open(self.episode_dir / "events.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self.record("episode_start", **meta)
        return self.episode_dir

    def record(self, kind: str, **data) -> None:
        """Append ``{"kind": kind, "wall_time": ..., **data}`` as one line (thread-safe; no-op before
        :meth:`start_episode`)."""
        line = json.dumps({"kind": kind, "wall_time": time.time(), **data}, default=_jsonable)
        with self._lock:
            if self._file is None:
                return
            self._file.write(line + "\n")
            self._file.flush()
            if self.fsync:
                os.fsync(self._file.fileno())

    def frame(self, frame: np.ndarray, segment: int, waypoint: int) -> Path | None:
        """Write ``frame`` (H, W, 3) uint8 RGB as a PNG; returns its path."""
        if self.episode_dir is None:
            return None
        path = self.episode_dir / "frames" / f"seg{segment:04d}_wp{waypoint:02d}.png"
        cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        return path

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None
