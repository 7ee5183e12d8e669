"""Bench cells spread over workers that share one output directory.

A *worker* (:func:`run_worker`) is the bench's one walker
(:class:`~robustseg.bench.scheduler.Scheduler`) on a claim board shared by the workers: it
computes whatever is neither cached nor claimed by a live worker: trainings first (a cell
waits until its training is done, by whichever worker trains it), then cells. Every unit is claimed
atomically (:class:`~robustseg.bench.claims.ClaimBoard`, ``OUT/cache/claims/``) and its
result is written (atomically) before the claim is released, so no unit is computed twice and none
is lost: a worker killed with ``kill -9`` leaves a stale claim that the next worker takes
over (same host: the pid is dead; another host: the heartbeat is older than the lease).
Workers write no results; :func:`~robustseg.bench.runner.run_bench` assembles them from the
cache afterwards (a plain rerun computes whatever is still missing; ``merge=True`` only
assembles), and ``robustseg bench`` then publishes the reports.

- ``robustseg bench --workers N``: :func:`run_workers` spawns N local worker processes,
  waits for them; then ``robustseg bench`` assembles the results and publishes the reports.
- ``robustseg bench --shard i/n`` (one per machine or SLURM array task): a worker that only
  takes the trainings ``k`` with ``k % n == i`` (in grid order: models, then defenses) and
  their cells, so shards never wait for each other; then ``robustseg bench --merge``.
- under ``torchrun`` a worker is the whole process group: rank 0 takes the claims and
  writes, the others follow its broadcast decisions, trainings use DDP and evaluations
  are sharded.

Each worker appends one line per computed unit to ``OUT/cache/workers/<worker>.jsonl``
(``{"unit": "train"|"cell"|"gallery", "hash": ..., "worker": ...}``; ``gallery`` only
when a cell cached without its gallery gets one), and cell and training records
carry a ``worker`` field: who computed what.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from rich.console import Console

from robustseg.bench.cache_format import open_cache
from robustseg.bench.claims import ClaimBoard
from robustseg.bench.config import BenchConfig
from robustseg.bench.grid import prepare
from robustseg.bench.scheduler import Scheduler
from robustseg.engine import distributed as _dist
from robustseg.errors import ConfigError, RobustSegError
from robustseg.rundir.store import BenchStore

__all__ = ["WorkerSummary", "parse_shard", "run_worker", "run_workers"]

logger = logging.getLogger(__name__)


def parse_shard(value: str | None) -> tuple[int, int] | None:
    """Parse ``"i/n"`` (0 <= i < n) as given to ``--shard``; ``None`` stays ``None``.

    Raises:
        ConfigError: anything else, naming the value.

    Example:
        >>> parse_shard("1/4")
        (1, 4)
    """
    if value is None:
        return None
    text = str(value).strip()
    parts = text.split("/")
    try:
        if len(parts) != 2:
            raise ValueError
        index, count = int(parts[0]), int(parts[1])
    except ValueError:
        raise ConfigError(
            f"Expected `--shard` as INDEX/COUNT with integers 0 <= INDEX < COUNT, but got "
            f"{value!r}",
            hint="e.g. --shard 0/4 ... --shard 3/4, or --shard "
            "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT with --array=0-3",
        ) from None
    if count < 1 or not 0 <= index < count:
        raise ConfigError(
            f"Expected `--shard` INDEX/COUNT with 0 <= INDEX < COUNT, but got {value!r}",
            hint="indices start at 0: with 4 shards use 0/4, 1/4, 2/4 and 3/4",
        )
    return index, count


@dataclass
class WorkerSummary:
    """What one worker computed.

    Attributes:
        worker: its name.
        trained: train hashes it trained.
        cells: cell hashes it evaluated.
        seconds: wall time.
    """

    worker: str
    trained: list[str] = field(default_factory=list)
    cells: list[str] = field(default_factory=list)
    seconds: float = 0.0


def _default_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def run_worker(
    config: BenchConfig,
    *,
    shard: tuple[int, int] | None = None,
    worker: str | None = None,
    progress: bool = False,
    console: Console | None = None,
    poll_s: float = 1.0,
    lease_s: float = 600.0,
    heartbeat_s: float = 30.0,
) -> WorkerSummary:
    """Compute the grid's uncached, unclaimed trainings and cells until all are cached.

    This is the bench's one :class:`~robustseg.bench.scheduler.Scheduler` on a
    :class:`~robustseg.bench.claims.ClaimBoard` in ``OUT/cache/claims/``.

    Args:
        config: the bench config (the same for every worker).
        shard: ``(i, n)``: only the trainings ``k % n == i`` and their cells.
        worker: this worker's name (default ``host:pid``).
        progress: progress bars.
        console: where to print.
        poll_s: how long to wait when everything left is claimed by other workers.
        lease_s: claims of other hosts older than this are stale.
        heartbeat_s: how often held claims are refreshed.

    Returns:
        The :class:`WorkerSummary`.

    Raises:
        ConfigError: bad config or shard, or an output directory of another config.
    """
    started = time.perf_counter()
    name = worker or _default_name()
    prep = prepare(config)
    store = BenchStore(config.out)
    _dist.run_on_main(lambda: open_cache(store.root))  # before the cache is read
    _dist.run_on_main(lambda: store.claim(config.to_dict(), prep.config_hash, overwrite=False))
    board = None  # only the main rank claims; the others follow its decisions
    if _dist.is_main():
        board = ClaimBoard(store.claims, worker=name, lease_s=lease_s, heartbeat_s=heartbeat_s)
    mine = [b for k, b in enumerate(prep.trainings()) if shard is None or k % shard[1] == shard[0]]
    progress = progress and _dist.is_main()
    scheduler = Scheduler(
        prep, store, board, worker=name, trainings=mine, progress=progress, console=console
    )
    walked = scheduler.run(poll_s=poll_s)
    seconds = time.perf_counter() - started
    summary = WorkerSummary(name, trained=walked.trained, cells=walked.cells, seconds=seconds)
    logger.info(
        "worker %s: trained %d, evaluated %d cells in %.1f s",
        name,
        len(summary.trained),
        len(summary.cells),
        summary.seconds,
    )
    return summary


def _worker_main(config: BenchConfig, shard: tuple[int, int] | None, name: str) -> None:
    run_worker(config, shard=shard, worker=name, progress=False)


def run_workers(
    config: BenchConfig,
    workers: int,
    *,
    shard: tuple[int, int] | None = None,
    names: Sequence[str] | None = None,
) -> None:
    """Run ``workers`` local worker processes (spawned) on ``config`` and wait for them.

    Each process uses ``torch.get_num_threads() // workers`` threads (at least 1) unless
    ``OMP_NUM_THREADS`` is set.

    Args:
        config: the bench config.
        workers: number of processes (>= 1).
        shard: passed to every worker (see :func:`run_worker`).
        names: worker names (default ``host:pid`` of each process).

    Raises:
        ConfigError: a bad number of workers, or under torchrun.
        RobustSegError: a worker failed (its exit code is named; the cache keeps its work).
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"Expected `--workers` to be an int >= 1, but got {workers!r}")
    if _dist.requested_world_size() > 1:
        raise ConfigError(
            f"Expected either torchrun (WORLD_SIZE={os.environ.get('WORLD_SIZE')}) or "
            f"--workers {workers}, not both",
            hint="under torchrun the process group is one worker; start several torchrun "
            "jobs (e.g. with --shard) to have several workers",
        )
    context = multiprocessing.get_context("spawn")
    threads = max(1, torch.get_num_threads() // workers)
    env_threads = os.environ.get("OMP_NUM_THREADS")
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    processes = []
    try:
        for index in range(workers):
            name = names[index] if names is not None else f"{socket.gethostname()}:w{index}"
            process = context.Process(
                target=_worker_main, args=(config, shard, name), name=f"robustseg-{name}"
            )
            process.start()
            processes.append(process)
        for process in processes:
            process.join()
    finally:
        if env_threads is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        for process in processes:
            if process.is_alive():
                process.terminate()
                process.join()
    failed = [(p.name, p.exitcode) for p in processes if p.exitcode != 0]
    if failed:
        raise RobustSegError(
            f"Bench worker(s) failed: {', '.join(f'{n} (exit code {c})' for n, c in failed)}",
            hint="rerun: finished trainings and cells are kept in the cache",
        )
