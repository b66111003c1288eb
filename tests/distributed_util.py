"""The data-parallel tests' ranks (:func:`sb3_worldvln.distributed.spawn_loopback_ranks`) each work in a
folder of their own, so what a rank writes is seen."""

from __future__ import annotations

import os
import pathlib


def enter_rank_folder(rank: int, root: str | os.PathLike) -> pathlib.Path:
    """Make ``root/rank{rank}`` (new, so empty) this process's working folder and return it."""
    workdir = pathlib.Path(root) / f"rank{rank}"
    workdir.mkdir()
    os.chdir(workdir)
    return workdir


def files_under(folder: pathlib.Path) -> list[str]:
    """The files under ``folder``, relative to it, sorted."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
