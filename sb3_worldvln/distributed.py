"""Data-parallel plumbing on plain ``torch.distributed``, for training under ``torchrun``.

``torchrun`` starts one process per worker and gives each its place in the environment (``RANK``,
``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``); :func:`init_distributed` reads them
and joins the process group (gloo on CPU, nccl on CUDA, chosen from the device). Everything else takes
the :class:`DistContext` it returns and is a no-op at world size 1, so code written for torchrun runs
unchanged (and exactly as before) in one plain process:

* :func:`broadcast_module`: copy rank 0's parameters and buffers to every rank (start of training);
  :func:`sync_buffers` makes the buffers that training forwards update agree again after an update;
* :func:`all_reduce_gradients`: the (optionally weighted) mean of every rank's gradients, in flat
  buckets, between ``backward`` and the optimizer step; :class:`GradientAllReduceHook` does it at the
  end of every backward pass for training loops one does not own (SB3's PPO);
* :func:`all_reduce_values`: a few numbers summed or maxed over ranks (step counts, stop flags);
  :func:`broadcast_object`: rank 0's picklable value on every rank (a checkpoint only it reads);
  :class:`TensorSync`: in-place sum and broadcast of single tensors, for a module that must agree
  across ranks inside its own forward pass (the tokenizer's dead-code restarts);
* :func:`main_process_first`: rank 0 runs a block (a collection the others then read) before the rest;
* :func:`check_identical`: a digest of a module's bits gathered from every rank (tests, debug flag);
* :func:`main_process_only`: a decorator for writes (checkpoints, logs) that only rank 0 makes;
* :func:`spawn_loopback_ranks`: N ranks on this machine as torchrun would start them (benchmarks, tests).

Why flat buckets rather than ``DistributedDataParallel``: DDP all-reduces from inside the forward
pass of the module it wraps, but SB3 calls its policy's methods (``evaluate_actions``,
``evaluate_segment``) directly, never a wrapper's ``forward``. One all-reduce per bucket of up to
:data:`BUCKET_BYTES` after ``backward`` moves the same bytes as DDP's buckets but does not overlap
them with the backward pass (which hides at most the backward's own time): 1 to 2 % of an optimizer
step for the ``tiny`` and ``small`` presets (0.2M and 0.7M trainable parameters) on loopback; ``base``
(50M) on slow links is bound by the all-reduce either way (``docs/scaling.md``). In exchange it needs
no wrapper, supports parameters that some ranks leave without a gradient, and weighs ranks by how
many samples their minibatch held.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import socket
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any, TypeVar

import torch as th
import torch.distributed as dist
from torch import nn

from sb3_worldvln.devices import resolve_device
from sb3_worldvln.errors import UsageError

# A bucket's size bound (bytes), DDP's default: large enough that per-call latency is amortised,
# small enough that the flat copy does not double a big model's memory.
BUCKET_BYTES = 25 * 2**20
#: How long a collective waits for the other ranks before failing (a dead rank must not hang the rest).
DEFAULT_TIMEOUT_S = 600.0
#: How long :func:`main_process_first` lets the other ranks wait for rank 0 (a demonstration collection).
MAIN_FIRST_TIMEOUT_S = 24 * 3600.0
#: torchrun's variables that place a process; all or none of the first three must be set.
TORCHRUN_VARIABLES = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")

F = TypeVar("F", bound=Callable[..., Any])


@dataclass(frozen=True)
class DistContext:
    """Where this process sits in a data-parallel run.

    :param rank: global rank, 0 to ``world_size - 1``.
    :param world_size: number of processes (1: no process group, every helper is a no-op).
    :param local_rank: rank on this node (which GPU it drives).
    :param device: the device this rank computes on.
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: th.device = field(default_factory=lambda: th.device("cpu"))

    @property
    def is_main(self) -> bool:
        """Rank 0: the only one that writes checkpoints, logs and models."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        """More than one process: collectives are needed."""
        return self.world_size > 1


def torchrun_placement() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) outside torchrun.

    :raises ValueError: for a partial or inconsistent placement.
    """
    names = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
    present = [name for name in names if name in os.environ]
    if not present:
        return 0, 1, 0
    if len(present) != len(names):
        raise ValueError(f"torchrun sets {names} together; only {present} are set")
    try:
        rank, world_size, local_rank = (int(os.environ[name]) for name in names)
    except ValueError as err:
        raise ValueError(f"{names} must be integers: {err}") from err
    if not (world_size >= 1 and 0 <= rank < world_size and local_rank >= 0):
        raise ValueError(
            f"RANK={rank} WORLD_SIZE={world_size} LOCAL_RANK={local_rank}: valid is 0 <= RANK < WORLD_SIZE, "
            "LOCAL_RANK >= 0"
        )
    return rank, world_size, local_rank


def rank_device(device: th.device | str, local_rank: int) -> th.device:
    """The device of a rank: ``"auto"`` is CUDA where available, and a CUDA device without an index
    is the GPU ``local_rank`` (one GPU per process, as torchrun's ``--nproc_per_node`` lays them out).

    :raises UsageError: a ``local_rank`` past the machine's GPUs (one line; CUDA's own error is an
        "invalid device ordinal" deep inside the process group's start).
    """
    device = resolve_device("auto") if device == "auto" else th.device(device)
    if device.type == "cuda" and device.index is None:
        device = th.device("cuda", local_rank)
    if device.type == "cuda" and device.index >= th.cuda.device_count():
        raise UsageError(f"the process with LOCAL_RANK={local_rank} would drive GPU {device.index}, but this machine "
                         f"has {th.cuda.device_count()} CUDA device(s); start at most that many processes per node "
                         "(torchrun --nproc_per_node)")
    return device


def init_distributed(device: th.device | str = "auto", timeout_s: float = DEFAULT_TIMEOUT_S) -> DistContext:
    """Join torchrun's process group (once per process) and return this rank's context.

    Outside torchrun or at ``WORLD_SIZE=1`` no group is made and the context is the single-process one.
    The backend follows the device: nccl for CUDA, gloo for CPU. The rendezvous is torchrun's
    (``MASTER_ADDR``/``MASTER_PORT``, set by it from ``--master_addr`` or ``--rdzv_endpoint``).

    :param device: this process's device, ``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``.
    :param timeout_s: seconds a collective waits for the other ranks before raising.
    """
    rank, world_size, local_rank = torchrun_placement()
    device = rank_device(device, local_rank)
    if device.type == "cuda":
        th.cuda.set_device(device)
    if world_size == 1:
        return DistContext(device=device)
    if not dist.is_initialized():
        missing = [name for name in TORCHRUN_VARIABLES[3:] if name not in os.environ]
        if missing:
            raise ValueError(f"WORLD_SIZE={world_size} but {missing} are not set; launch with torchrun")
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(
            backend, rank=rank, world_size=world_size, timeout=timedelta(seconds=timeout_s),
            device_id=device if device.type == "cuda" else None,
        )
    return DistContext(rank, world_size, local_rank, device)


def current_context(device: th.device | str = "cpu") -> DistContext:
    """The context of the process group this process already joined, or the single-process one."""
    device = th.device(device)
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return DistContext(device=device)
    _, _, local_rank = torchrun_placement()
    return DistContext(dist.get_rank(), dist.get_world_size(), local_rank, device)


def shutdown() -> None:
    """Leave the process group (if one was joined); the end of a torchrun entry point."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


# ---------------------------------------------------------------------------------- local launch
def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 free now (for a process group's rendezvous)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _loopback_rank(rank: int, world_size: int, port: int, queue: Any, worker: Callable[..., Any],
                   args: tuple[Any, ...]) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port), OMP_NUM_THREADS="1")
    th.set_num_threads(1)
    queue.put((rank, worker(rank, world_size, *args)))


def spawn_loopback_ranks(worker: Callable[..., Any], world_size: int, *args: Any) -> dict[int, Any]:
    """Run ``worker(rank, world_size, *args)`` (a module-level function; picklable arguments) in
    ``world_size`` spawned processes placed as torchrun places them on one machine: its variables, the
    rendezvous on a free 127.0.0.1 port, one thread each. The worker joins the group itself
    (:func:`init_distributed`). Returns what each rank's worker returned (picklable), by rank.

    :raises torch.multiprocessing.ProcessRaisedException: when a rank's worker raised.
    """
    import torch.multiprocessing as mp

    queue = mp.get_context("spawn").SimpleQueue()
    ranks = mp.start_processes(_loopback_rank, args=(world_size, free_loopback_port(), queue, worker, args),
                               nprocs=world_size, start_method="spawn", join=False)
    # Read while the ranks run: a result larger than the pipe's buffer (64 KiB) blocks its rank's put,
    # so reading only once every rank has exited would wait forever.
    results: dict[int, Any] = {}
    finished = False
    while not finished:
        finished = ranks.join(timeout=0.05)  # raises as soon as a rank has raised
        while not queue.empty():
            rank, result = queue.get()
            results[rank] = result
    return results


# ------------------------------------------------------------------------------------ collectives
def _buckets(tensors: Sequence[th.Tensor], limit: int) -> Iterator[list[th.Tensor]]:
    """Consecutive runs of tensors of one dtype and device, each at most ``limit`` bytes (a single
    larger tensor is a bucket on its own)."""
    bucket: list[th.Tensor] = []
    size = 0
    for tensor in tensors:
        nbytes = tensor.numel() * tensor.element_size()
        same = not bucket or (tensor.dtype, tensor.device) == (bucket[0].dtype, bucket[0].device)
        if bucket and (not same or size + nbytes > limit):
            yield bucket
            bucket, size = [], 0
        bucket.append(tensor)
        size += nbytes
    if bucket:
        yield bucket


def _unflatten_into(flat: th.Tensor, tensors: Sequence[th.Tensor]) -> None:
    offset = 0
    for tensor in tensors:
        n = tensor.numel()
        tensor.copy_(flat[offset : offset + n].view_as(tensor))
        offset += n


def _state_tensors(module: nn.Module) -> list[th.Tensor]:
    """The tensors of ``module.state_dict()`` (parameters and persistent buffers, what a save keeps),
    sharing their storage. Non-persistent buffers are rebuilt from the config or are training
    statistics that are not saved, so they are left alone."""
    return list(module.state_dict(keep_vars=True).values())


def _broadcast(tensors: Sequence[th.Tensor], src: int, bucket_bytes: int) -> None:
    with th.no_grad():
        for bucket in _buckets([t.data for t in tensors], bucket_bytes):
            flat = th.cat([t.reshape(-1) for t in bucket])
            dist.broadcast(flat, src)
            _unflatten_into(flat, bucket)


def broadcast_module(module: nn.Module, ctx: DistContext, src: int = 0, bucket_bytes: int = BUCKET_BYTES) -> None:
    """Overwrite every rank's parameters and persistent buffers of ``module`` with rank ``src``'s, in place."""
    if ctx.active:
        _broadcast(_state_tensors(module), src, bucket_bytes)


def sync_buffers(module: nn.Module, ctx: DistContext, bucket_bytes: int = BUCKET_BYTES) -> None:
    """Make the persistent buffers that training-mode forwards update (not the optimizer) agree again:
    boolean ones are OR-ed over ranks (a mask of what training has seen, such as the text encoder's
    ``trained_ids``, keeps every rank's), the others take rank 0's (DDP's ``broadcast_buffers``)."""
    if not ctx.active:
        return
    parameters = {id(p) for p in module.parameters()}
    buffers = [t for t in _state_tensors(module) if id(t) not in parameters]
    masks = [b for b in buffers if b.dtype == th.bool]
    if masks:
        flat = th.cat([b.reshape(-1) for b in masks]).to(th.uint8)
        dist.all_reduce(flat, dist.ReduceOp.MAX)
        _unflatten_into(flat.bool(), masks)
    _broadcast([b for b in buffers if b.dtype != th.bool], 0, bucket_bytes)


def all_reduce_gradients(
    parameters: Iterable[nn.Parameter], ctx: DistContext, weight: float = 1.0, bucket_bytes: int = BUCKET_BYTES
) -> None:
    """Replace each rank's gradients by the weighted mean over ranks: ``sum_r w_r g_r / sum_r w_r``.

    With the default ``weight=1`` this is DDP's plain mean. A rank whose loss is a mean over its
    minibatch passes the minibatch's size, so the result is the mean over the union of all ranks'
    samples however unevenly they are split (a rank with nothing to train on passes 0 and takes part
    with zeros). A parameter without a gradient on one rank counts as zeros there; one without a
    gradient on every rank keeps ``grad=None`` (the optimizer skips it, as in one process). Only
    parameters with ``requires_grad`` take part; every rank must hold the same ones, in the same order.

    :raises RuntimeError: if every rank's weight is 0 (no gradient to average).
    """
    if not ctx.active:
        return
    params = [p for p in parameters if p.requires_grad]
    if not params:
        return
    device = params[0].device
    # Which parameters have a gradient here, then this rank's weight: reduced in front of the first
    # bucket, so the total weight is known before any gradient is written back.
    meta = th.tensor([p.grad is not None for p in params] + [weight], dtype=th.float64, device=device)
    reduced: list[tuple[th.Tensor, list[nn.Parameter], int]] = []
    for index, bucket in enumerate(_buckets(params, bucket_bytes)):
        grads = [(p.grad if p.grad is not None else th.zeros_like(p)).reshape(-1) for p in bucket]
        flat = th.cat(grads).mul_(weight)
        head = len(meta) if index == 0 else 0
        if head:
            flat = th.cat([meta.to(flat.dtype), flat])
        dist.all_reduce(flat)
        reduced.append((flat, bucket, head))
    first = reduced[0][0]
    has_grad, total = first[: len(params)] > 0, float(first[len(params)])
    if total <= 0:
        raise RuntimeError(f"all_reduce_gradients: the ranks' weights sum to {total}; at least one must be > 0")
    present = dict(zip(map(id, params), has_grad.tolist()))
    for flat, bucket, head in reduced:
        flat = flat[head:].div_(total)
        offset = 0
        for p in bucket:
            n = p.numel()
            if present[id(p)]:
                grad = flat[offset : offset + n].view_as(p)
                if p.grad is None:
                    p.grad = grad.clone()
                else:
                    p.grad.copy_(grad)
            offset += n


def all_reduce_values(values: Sequence[float], ctx: DistContext, op: str = "sum") -> list[float]:
    """``values`` summed (``op="sum"``) or maxed (``"max"``) element-wise over ranks, as float64."""
    ops = {"sum": dist.ReduceOp.SUM, "max": dist.ReduceOp.MAX}
    if op not in ops:
        raise ValueError(f"op={op!r} is not valid; choose one of {tuple(ops)}")
    if not ctx.active:
        return [float(v) for v in values]
    tensor = th.tensor(list(values), dtype=th.float64, device=ctx.device)
    dist.all_reduce(tensor, ops[op])
    return tensor.tolist()


def all_gather_objects(value: Any, ctx: DistContext) -> list[Any]:
    """Every rank's ``value`` (picklable), in rank order; ``[value]`` at world size 1."""
    if not ctx.active:
        return [value]
    gathered: list[Any] = [None] * ctx.world_size
    dist.all_gather_object(gathered, value)
    return gathered


def broadcast_object(value: Any, ctx: DistContext, src: int = 0) -> Any:
    """Rank ``src``'s ``value`` (picklable) on every rank; ``value`` itself at world size 1."""
    if not ctx.active:
        return value
    holder = [value]
    dist.broadcast_object_list(holder, src, device=ctx.device)
    return holder[0]


@dataclass(frozen=True)
class TensorSync:
    """In-place collectives on one tensor at a time, for code below the training layer that must agree
    across ranks in the middle of a forward pass (it takes this object, not a process group). No-ops at
    world size 1."""

    ctx: DistContext

    def sum_(self, tensor: th.Tensor) -> None:
        """``tensor`` summed over ranks, in place."""
        if self.ctx.active:
            dist.all_reduce(tensor)

    def broadcast_(self, tensor: th.Tensor) -> None:
        """Rank 0's ``tensor`` on every rank, in place."""
        if self.ctx.active:
            dist.broadcast(tensor, 0)


@contextlib.contextmanager
def main_process_first(ctx: DistContext, timeout_s: float = MAIN_FIRST_TIMEOUT_S) -> Iterator[None]:
    """Rank 0 runs the block first and the other ranks only once it has left it: for work whose result
    the others then read instead of making it again (a demonstration collection, a download).

    The others wait up to ``timeout_s`` on a gloo group of their own (the run's collectives keep their
    shorter timeout).

    :raises RuntimeError: on the other ranks, if rank 0's block raised (its own error is raised there).
    """
    if not ctx.active:
        yield
        return
    group = dist.new_group(backend="gloo", timeout=timedelta(seconds=timeout_s))
    done = th.zeros(1, dtype=th.uint8)
    try:
        if ctx.is_main:
            try:
                yield
                done.fill_(1)
            finally:
                dist.broadcast(done, 0, group=group)
        else:
            dist.broadcast(done, 0, group=group)
            if not done.item():
                raise RuntimeError(f"rank {ctx.rank}: rank 0 failed in the work this rank waits for (see its error)")
            yield
    finally:
        dist.destroy_process_group(group)


class GradientAllReduceHook:
    """Run :func:`all_reduce_gradients` at the end of every backward pass that reaches ``parameters``.

    For training loops one does not own (SB3's ``PPO.train``): the reduction happens after ``backward``
    has accumulated every gradient and before the loop's gradient clipping and optimizer step, as in
    DDP. Each parameter gets a post-accumulate-grad hook; the first to fire in a backward pass queues
    the reduction on the autograd engine's end-of-pass callbacks (what DDP's reducer does in C++).
    Every rank must run the same number of backward passes. :meth:`remove` takes the hooks off.
    """

    def __init__(self, parameters: Iterable[nn.Parameter], ctx: DistContext) -> None:
        self.ctx = ctx
        self._params = [p for p in parameters if p.requires_grad]
        self._queued = False
        self._handles = [p.register_post_accumulate_grad_hook(self._on_grad) for p in self._params]

    def _on_grad(self, _: th.Tensor) -> None:
        if not self._queued:
            self._queued = True
            th.autograd.Variable._execution_engine.queue_callback(self._reduce)  # type: ignore[attr-defined]

    def _reduce(self) -> None:
        self._queued = False
        all_reduce_gradients(self._params, self.ctx)

    def remove(self) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []


# ----------------------------------------------------------------------------------- consistency
def module_digest(module: nn.Module) -> int:
    """A 63-bit digest of the exact bits of ``module``'s state (parameters and persistent buffers;
    local, no collective)."""
    digest = hashlib.blake2b(digest_size=8)
    for tensor in _state_tensors(module):
        digest.update(tensor.detach().cpu().contiguous().view(-1).view(th.uint8).numpy().tobytes())
    return int.from_bytes(digest.digest(), "little") >> 1


def check_identical(module: nn.Module, ctx: DistContext, name: str = "module") -> int:
    """Gather every rank's :func:`module_digest` of ``module`` and return it if all are equal.

    :raises RuntimeError: naming the ranks whose bits differ from rank 0's.
    """
    digests = all_gather_objects(module_digest(module), ctx)
    differing = [rank for rank, value in enumerate(digests) if value != digests[0]]
    if differing:
        raise RuntimeError(f"{name} differs from rank 0's on ranks {differing} (digests {digests})")
    return digests[0]


def main_process_only(function: F) -> F:
    """Make ``function`` a no-op returning None on every rank but 0 (of the joined process group):
    for writes of checkpoints, logs and models, which one copy of the identical weights suffices for."""

    @functools.wraps(function)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if current_context().is_main:
            return function(*args, **kwargs)
        return None

    return wrapper  # type: ignore[return-value]
