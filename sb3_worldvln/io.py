"""Crash-safe file writes: write to a temporary file in the same folder, then rename over the target.

A crash mid-write leaves the previous file (or none), never a truncated one.
"""

from __future__ import annotations

import os
import tempfile


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".", suffix=".tmp")
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; give the file the usual permissions
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_save_model(model, path: str | os.PathLike) -> None:
    """Write an SB3 model's zip (``model.save``) atomically: a crash never leaves a truncated zip."""
    import io

    buffer = io.BytesIO()
    model.save(buffer)
    atomic_write_bytes(path, buffer.getvalue())


def atomic_write_png(path: str | os.PathLike, rgb) -> None:
    """Write an (H, W, 3) uint8 RGB image as PNG, atomically."""
    import cv2

    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"could not encode {os.fspath(path)!r} as PNG")
    atomic_write_bytes(path, data.tobytes())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
