"""torch.distributed plumbing: the process group, rank helpers, shards and collectives.

robustseg runs as one plain process unless it is started by ``torchrun`` (or anything else
that sets the ``torch.distributed`` environment variables ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT``) with ``WORLD_SIZE > 1``. Then
:func:`init` (called by the CLI, :func:`~robustseg.engine.train`,
:func:`~robustseg.engine.evaluate` and the bench) creates the process group once:

- backend ``cpu:gloo,cuda:nccl`` when CUDA is available (CUDA tensors go over NCCL, CPU
  tensors and pickled objects over gloo), plain ``gloo`` on CPU-only machines;
- each rank uses ``cuda:LOCAL_RANK`` (see :func:`resolve_device`);
- the group is destroyed at interpreter exit.

Without ``WORLD_SIZE`` (or with ``WORLD_SIZE=1``) nothing here creates a group and every
helper answers as for a single process (rank 0 of 1), so library code can call them
unconditionally.

Shards: evaluation splits the *batches* a single process would run (contiguous runs of
whole batches per rank, :func:`shard_batches`), so every rank computes exactly the batches
one process would have computed, bit for bit, and the gathered per-image results equal the
single-process ones. Training uses :class:`ShardedBatchSampler`: the global batches of a
single process (same seeded order), each rank taking its contiguous slice of every batch.

Example:
    >>> from robustseg.engine import distributed
    >>> distributed.is_distributed(), distributed.rank(), distributed.world_size()
    (False, 0, 1)
    >>> distributed.shard_batches(7, 2, rank=1, world=2)
    [[4, 5], [6]]
"""

from __future__ import annotations

import atexit
import datetime
import logging
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, TypeVar

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Sampler

from robustseg.errors import ConfigError, RobustSegError

__all__ = [
    "DistributedObjective",
    "ShardedBatchSampler",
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
    "resolve_device",
    "run_on_main",
    "shard_batches",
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


def resolve_device(device: str | torch.device) -> torch.device:
    """The device this process uses: ``"auto"`` and strings checked, ``cuda:LOCAL_RANK`` in a group.

    ``"auto"`` means CUDA when available, else CPU. In a process group (``torchrun``) a CUDA
    device without index becomes ``cuda:LOCAL_RANK``, so every rank of a node uses its own GPU;
    an explicit ``cuda:N`` and the CPU are kept. Resolving a resolved device again gives the
    same device.

    Args:
        device: ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or a :class:`torch.device`.

    Returns:
        The device.

    Raises:
        ConfigError: an unknown device string, or CUDA asked for but not available.

    Example:
        >>> from robustseg.engine import resolve_device
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    if isinstance(device, torch.device):
        resolved = device
    elif device == "auto":
        resolved = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            resolved = torch.device(device)
        except (RuntimeError, TypeError):
            raise ConfigError(
                "Expected argument `device` to be 'auto', 'cpu', 'cuda' or 'cuda:N', "
                f"but got {device!r}"
            ) from None
        if resolved.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"Device '{device}' was asked for, but CUDA is not available")
    if is_distributed() and resolved.type == "cuda" and resolved.index is None:
        return torch.device("cuda", local_rank())
    return resolved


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


def shard_batches(n: int, batch_size: int, *, rank: int, world: int) -> list[list[int]]:
    """The evaluation batches of one rank: a contiguous run of a single process's batches.

    One process would run ``[0, b), [b, 2b), ...`` (the last batch possibly short); the
    batches are split into ``world`` contiguous runs whose lengths differ by at most one,
    so concatenating the ranks' results in rank order gives dataset order.

    Args:
        n: number of items.
        batch_size: items per batch.
        rank: this rank.
        world: number of ranks.

    Returns:
        The batches (lists of dataset indices) of ``rank``; empty when there are fewer
        batches than ranks.
    """
    batches = [list(range(s, min(s + batch_size, n))) for s in range(0, n, batch_size)]
    per, extra = divmod(len(batches), world)
    start = rank * per + min(rank, extra)
    return batches[start : start + per + (1 if rank < extra else 0)]


class ShardedBatchSampler(Sampler[list[int]]):
    """This rank's part of the batches a single process would train on.

    The global batches are those of a single process's shuffled DataLoader with a generator
    seeded ``seed`` (same permutation, same dropped ragged batch); rank ``r`` takes items
    ``[r * b / world, (r + 1) * b / world)`` of every global batch of size ``b``, so the
    union of the ranks' batches of step ``k`` is exactly the single-process batch ``k``.

    Args:
        n: number of items.
        batch_size: the global batch size (a multiple of ``world``).
        seed: the seed of the single-process loader's generator.
        rank: this rank.
        world: number of ranks.

    Raises:
        ConfigError: ``batch_size`` is not a multiple of ``world``.
    """

    def __init__(self, n: int, batch_size: int, *, seed: int, rank: int, world: int) -> None:
        if batch_size % world:
            raise ConfigError(
                f"Expected the batch size ({batch_size}) to be a multiple of the number of "
                f"processes ({world}) for distributed training",
                hint="the batch size is global: each process gets batch_size / WORLD_SIZE",
            )
        self.n = n
        self.batch_size = batch_size
        self.seed = seed
        self.rank = rank
        self.world = world

    def global_batches(self) -> list[list[int]]:
        """The single-process batches (same draws from the same seeded generator)."""
        generator = torch.Generator()
        generator.manual_seed(self.seed)
        loader: DataLoader[Any] = DataLoader(
            range(self.n),  # type: ignore[arg-type]
            batch_size=self.batch_size,
            shuffle=True,
            drop_last=True,
            generator=generator,
        )
        return [batch.tolist() for batch in loader]

    def __iter__(self) -> Iterator[list[int]]:
        local = self.batch_size // self.world
        for batch in self.global_batches():
            yield batch[self.rank * local : (self.rank + 1) * local]

    def __len__(self) -> int:
        return self.n // self.batch_size


class DistributedObjective(nn.Module):
    """A defense's training loss as a module, so that DDP can wrap the whole objective.

    ``DistributedDataParallel(DistributedObjective(model, defense))`` runs
    ``defense.loss(model, ...)`` inside DDP's forward: the defense calls ``model.forward``,
    ``forward_features`` (forward hooks) and its training attack on the plain model as
    usual, however many forward passes it needs, and DDP prepares one gradient all-reduce
    for the backward of the returned loss. (Calling the plain model outside DDP's forward
    would silently skip the all-reduce; calling the attack through DDP's forward would leave
    a reduction pending, since an attack only takes gradients with respect to the images.)

    Args:
        model: the model being trained (its parameters are this module's).
        defense: the defense (``loss(model, images, labels, sample_ids=...)``).
    """

    def __init__(self, model: nn.Module, defense: Any) -> None:
        super().__init__()
        self.model = model
        self.__dict__["defense"] = defense  # not a submodule, whatever its type

    def forward(
        self,
        images: torch.Tensor,
        labels: torch.Tensor,
        sample_ids: Sequence[int] | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """``defense.loss(model, images, labels, sample_ids=sample_ids)``."""
        loss, logs = self.__dict__["defense"].loss(
            self.model, images, labels, sample_ids=sample_ids
        )
        return loss, logs
