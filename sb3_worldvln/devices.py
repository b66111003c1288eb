"""Torch devices as a user names them, and host-to-device copies of rollout batches.

SB3's ``get_device("cuda")`` quietly falls back to the CPU where CUDA is missing; a command-line
``--device cuda`` should rather say so, and :func:`resolve_device` does (one line, a
:class:`~sb3_worldvln.errors.UsageError`). :func:`to_device` copies a numpy batch to a CUDA device
through pinned memory without blocking the host, so the host goes on queueing work while it travels.
"""

from __future__ import annotations

import numpy as np
import torch

from sb3_worldvln.errors import UsageError


def resolve_device(name: str | torch.device, flag: str = "--device") -> torch.device:
    """The device ``name`` names: ``"auto"`` (CUDA when available, else the CPU), ``"cpu"``, ``"cuda"``
    or ``"cuda:N"``.

    :param flag: what the user set, for the message.
    :raises UsageError: for a name torch does not read, or CUDA (or GPU ``N``) on a machine without it.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise UsageError(f"{flag} {name!r} is not a torch device; valid: auto, cpu, cuda, cuda:N") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise UsageError(f"{flag} {name!r}: CUDA is not available on this machine (torch {torch.__version__}); "
                             "use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise UsageError(f"{flag} {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                             f"so valid indices are 0 to {torch.cuda.device_count() - 1}")
    return device


def to_device(array: np.ndarray, device: torch.device | str) -> torch.Tensor:
    """``array`` as a tensor on ``device`` (same dtype): on CUDA copied from pinned host memory without
    blocking (a later kernel on the stream waits for it; the host does not), elsewhere as ``torch.as_tensor``.

    For whole batches (rollout observations, minibatches): pinning a few scalars costs more than it saves.
    """
    device = torch.device(device)
    if device.type != "cuda":
        return torch.as_tensor(array, device=device)
    return torch.from_numpy(np.ascontiguousarray(array)).pin_memory().to(device, non_blocking=True)


def obs_to_device(obs: np.ndarray | dict[str, np.ndarray], device: torch.device | str
                  ) -> torch.Tensor | dict[str, torch.Tensor]:
    """SB3's ``obs_as_tensor`` through :func:`to_device`: a Dict observation key by key."""
    if isinstance(obs, dict):
        return {key: to_device(value, device) for key, value in obs.items()}
    return to_device(obs, device)
