"""Spawned ranks on loopback for the data-parallel tests: each a torchrun-like process (torchrun's
variables, gloo on 127.0.0.1, one thread) in a working folder of its own, so what a rank writes is seen."""

from __future__ import annotations

import os
import pathlib
import socket
from collections.abc import Callable
from typing import Any

import torch
import torch.multiprocessing as mp


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def join_as_rank(rank: int, world_size: int, port: int, root: str | os.PathLike) -> pathlib.Path:
    """Make this process rank ``rank``: torchrun's variables, one thread, and ``root/rank{rank}`` (made
    empty) as its working folder, which it returns."""
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port), OMP_NUM_THREADS="1")
    torch.set_num_threads(1)
    workdir = pathlib.Path(root) / f"rank{rank}"
    workdir.mkdir()
    os.chdir(workdir)
    return workdir


def run_ranks(worker: Callable[..., None], world_size: int, *args: Any) -> dict[int, Any]:
    """Spawn ``world_size`` processes running ``worker(rank, world_size, port, queue, *args)`` (a
    module-level function); each puts ``(rank, result)`` on the queue. Returns the results by rank."""
    queue = mp.get_context("spawn").SimpleQueue()
    mp.start_processes(worker, args=(world_size, free_port(), queue, *args), nprocs=world_size, start_method="spawn")
    return dict(queue.get() for _ in range(world_size))


def files_under(folder: pathlib.Path) -> list[str]:
    """The files under ``folder``, relative to it, sorted."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
