"""torch.distributed plumbing: the process group, rank helpers and collectives.

robustseg runs as one plain process unless it is started by ``torchrun`` (or anything else
that sets the ``torch.distributed`` environment variables ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT``) with ``WORLD_SIZE > 1``. Then
:func:`init` (called by the CLI, :func:`~robustseg.engine.train`,
:func:`~robustseg.engine.evaluate` and the bench) creates the process group once:

- backend ``cpu:gloo,cuda:nccl`` when CUDA is available (CUDA tensors go over NCCL, CPU
  tensors and pickled objects over gloo), plain ``gloo`` on CPU-only machines;
- each rank uses ``cuda:LOCAL_RANK`` (see :func:`robustseg.engine.device.resolve_device`);
- the group is destroyed at interpreter exit.

Without ``WORLD_SIZE`` (or with ``WORLD_SIZE=1``) nothing here creates a group and every
helper answers as for a single process (rank 0 of 1), so library code can call them
unconditionally.

Which batches each rank runs is :mod:`robustseg.engine.loaders`' concern
(:func:`~robustseg.engine.loaders.shard_batches`,
:class:`~robustseg.engine.loaders.ShardedBatchSampler`).

Example:
    >>> from robustseg.engine import distributed
    >>> distributed.is_distributed(), distributed.rank(), distributed.world_size()
    (False, 0, 1)
"""

from __future__ import annotations

import atexit
import datetime
import logging
import os
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import torch
import torch.distributed as dist
from torch import nn

from robustseg.errors import ConfigError, RobustSegError

__all__ = [
    "all_reduce_mean",
    "barrier",
    "broadcast_object",
    "destroy",
    "gather_rows",
    "init",
    "is_distributed",
    "is_main",
    "local_rank",
    "rank",
    "requested_world_size",
    "run_on_main",
    "sync_buffers",
    "world_size",
]

logger = logging.getLogger(__name__)

T = TypeVar("T")

_created_here = False


def _env_int(name: str, default: int | None = None) -> int:
    raw = os.environ.get(name)
    if raw is None or raw.strip() == "":
        if default is None:
            raise ConfigError(
                f"Expected environment variable `{name}` for torch.distributed "
                f"(WORLD_SIZE={os.environ.get('WORLD_SIZE')!r}), but it is not set",
                hint="start the processes with torchrun, which sets RANK, WORLD_SIZE, "
                "LOCAL_RANK, MASTER_ADDR and MASTER_PORT",
            )
        return default
    try:
        return int(raw)
    except ValueError:
        raise ConfigError(
            f"Expected environment variable `{name}` to be an int, but got {raw!r}"
        ) from None


def requested_world_size() -> int:
    """``WORLD_SIZE`` from the environment (1 when unset).

    Raises:
        ConfigError: ``WORLD_SIZE`` is not a positive int.
    """
    size = _env_int("WORLD_SIZE", 1)
    if size < 1:
        raise ConfigError(f"Expected environment variable `WORLD_SIZE` >= 1, but got {size}")
    return size


def init(backend: str | None = None, timeout_s: float = 1800.0) -> bool:
    """Create the process group from the torchrun environment, once.

    Args:
        backend: ``None`` for the default (``cpu:gloo,cuda:nccl`` with CUDA, else ``gloo``),
            or any backend string ``torch.distributed.init_process_group`` accepts.
        timeout_s: collective timeout in seconds.

    Returns:
        Whether this process is part of a group of more than one process.

    Raises:
        ConfigError: ``WORLD_SIZE > 1`` but another torchrun variable is missing or bad.
        RobustSegError: the group could not be created (naming the rendezvous address).
    """
    global _created_here
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size() > 1
    size = requested_world_size()
    if size == 1:
        return False
    if not dist.is_available():
        raise RobustSegError("WORLD_SIZE > 1, but this torch build has no torch.distributed")
    for name in ("MASTER_ADDR", "MASTER_PORT"):
        if not os.environ.get(name):
            _env_int(name)  # raises the ConfigError naming the variable
    the_rank = _env_int("RANK")
    if not 0 <= the_rank < size:
        raise ConfigError(
            f"Expected environment variable `RANK` in [0, {size - 1}], but got {the_rank}"
        )
    if backend is None:
        backend = "cpu:gloo,cuda:nccl" if torch.cuda.is_available() else "gloo"
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank())
    address = f"{os.environ.get('MASTER_ADDR')}:{os.environ.get('MASTER_PORT')}"
    try:
        dist.init_process_group(
            backend=backend,
            init_method="env://",
            rank=the_rank,
            world_size=size,
            timeout=datetime.timedelta(seconds=timeout_s),
        )
    except (RuntimeError, ValueError) as exc:
        raise RobustSegError(
            f"Cannot join the torch.distributed group at {address} as rank {the_rank} of "
            f"{size} (backend {backend}): {exc}",
            hint="check MASTER_ADDR/MASTER_PORT (--rdzv-endpoint) and that every node can reach it",
        ) from exc
    _created_here = True
    atexit.register(destroy)
    logger.info("rank %d of %d joined %s (backend %s)", the_rank, size, address, backend)
    return True


def destroy() -> None:
    """Destroy the process group if :func:`init` created it (also run at exit)."""
    global _created_here
    if _created_here and dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
    _created_here = False


def is_distributed() -> bool:
    """Whether a process group of more than one process is initialised."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def rank() -> int:
    """This process's global rank (0 without a group)."""
    return dist.get_rank() if is_distributed() else 0


def world_size() -> int:
    """Number of processes in the group (1 without a group)."""
    return dist.get_world_size() if is_distributed() else 1


def local_rank() -> int:
    """``LOCAL_RANK`` (the process's index on its node; 0 when unset)."""
    return _env_int("LOCAL_RANK", 0)


def is_main() -> bool:
    """Whether this is rank 0 (always true without a group): the process that writes."""
    return rank() == 0


def barrier() -> None:
    """Wait for every rank (no-op without a group)."""
    if is_distributed():
        dist.barrier()


def broadcast_object(obj: T, src: int = 0) -> T:
    """``obj`` of rank ``src`` on every rank (pickled; returns ``obj`` without a group).

    Args:
        obj: any picklable object (ignored on ranks other than ``src``).
        src: the sending rank.

    Returns:
        Rank ``src``'s object.
    """
    if not is_distributed():
        return obj
    box: list[Any] = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def run_on_main(fn: Callable[[], T]) -> T:
    """Run ``fn`` on rank 0 only and give its result, or raise its exception, on every rank.

    This is how decisions (resume or not, which bench cell to claim) stay identical on all
    ranks, so no rank waits forever in a collective the others skipped.

    Args:
        fn: the work of rank 0 (reading checkpoints, taking claims, ...).

    Returns:
        ``fn()``'s result (broadcast from rank 0).

    Raises:
        Exception: whatever ``fn`` raised on rank 0, re-raised on every rank (a
            :class:`~robustseg.errors.RobustSegError` keeps its class and message).
    """
    if not is_distributed():
        return fn()
    outcome: tuple[bool, Any] = (True, None)
    if is_main():
        try:
            outcome = (True, fn())
        except Exception as exc:  # re-raised below, on every rank
            outcome = (False, exc)
    ok, value = broadcast_object(outcome)
    if not ok:
        raise value
    return value


def all_reduce_mean(values: Mapping[str, float]) -> dict[str, float]:
    """The mean of each value over the ranks (the same keys on every rank; one collective).

    Args:
        values: floats by name, e.g. a step's loss terms.

    Returns:
        The means by name (``values`` itself without a group).
    """
    if not is_distributed():
        return dict(values)
    names = sorted(values)
    tensor = torch.tensor([float(values[n]) for n in names], dtype=torch.float64)
    dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    tensor /= world_size()
    return {name: float(v) for name, v in zip(names, tensor.tolist(), strict=True)}


def gather_rows(tensor: torch.Tensor) -> torch.Tensor:
    """Concatenate every rank's ``tensor`` along dim 0, in rank order (sizes may differ).

    Args:
        tensor: ``[n_rank, ...]`` with the same trailing shape and dtype on every rank
            (``n_rank`` may be 0).

    Returns:
        ``[sum of n, ...]`` on every rank, on ``tensor``'s device (``tensor`` itself
        without a group).
    """
    if not is_distributed():
        return tensor
    size = torch.tensor([tensor.shape[0]], dtype=torch.int64, device=tensor.device)
    sizes = [torch.zeros_like(size) for _ in range(world_size())]
    dist.all_gather(sizes, size)
    counts = [int(s.item()) for s in sizes]
    longest = max(counts)
    padded = torch.zeros((longest, *tensor.shape[1:]), dtype=tensor.dtype, device=tensor.device)
    padded[: tensor.shape[0]] = tensor
    parts = [torch.empty_like(padded) for _ in counts]
    dist.all_gather(parts, padded.contiguous())
    return torch.cat([part[:count] for part, count in zip(parts, counts, strict=True)])


def sync_buffers(module: nn.Module) -> None:
    """Copy rank 0's buffers (BatchNorm running statistics, ...) to every rank.

    Plain BatchNorm under DDP updates its running statistics from each rank's local batch,
    so after a step the ranks differ slightly; the trainer calls this before validation and
    checkpoints so every rank evaluates the model that rank 0 saves.
    """
    if not is_distributed():
        return
    for buffer in module.buffers():
        dist.broadcast(buffer.data, src=0)
