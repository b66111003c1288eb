"""``spawn_loopback_ranks``: each rank is placed as torchrun places it, and its result comes back by rank
whatever its size (a result larger than a pipe's buffer once hung the launcher)."""

from __future__ import annotations

import os

import pytest
import torch.multiprocessing as mp

from sb3_worldvln.distributed import spawn_loopback_ranks, torchrun_placement

BIG = 1 << 20  # bytes: well over a pipe's 64 KiB buffer


def _placed(rank: int, world_size: int, size: int) -> tuple:
    return torchrun_placement(), os.environ["MASTER_ADDR"], bytes([rank]) * size


def _raising(rank: int, world_size: int) -> None:
    if rank == 1:
        raise ValueError("rank 1 failed")


@pytest.mark.timeout(120)
def test_every_rank_is_placed_and_a_large_result_comes_back():
    results = spawn_loopback_ranks(_placed, 2, BIG)
    assert sorted(results) == [0, 1]
    for rank, (placement, address, payload) in results.items():
        assert placement == (rank, 2, rank) and address == "127.0.0.1"
        assert payload == bytes([rank]) * BIG


@pytest.mark.timeout(120)
def test_a_rank_that_raises_raises_in_the_launcher():
    with pytest.raises(mp.ProcessRaisedException, match="rank 1 failed"):
        spawn_loopback_ranks(_raising, 2)
