"""The bench runner: train each (model, defense) once, evaluate every (attack, eps) cell.

Call it from Python as other teams' pipelines do::

    from robustseg.bench import BenchConfig, run_bench
    results = run_bench(BenchConfig(out=Path("runs/x"), epochs=3))
    rows, eps, values = results.matrix("segformer", "pgd")

The runner writes the results (``results.json``); the reports are the report's
(:func:`robustseg.report.publish_report`, which ``robustseg bench`` calls after it).

Each training and each cell is cached under a key of everything that determines it (see
:mod:`robustseg.bench.identity`), so a rerun, an interrupted run or a run with more eps
values redoes nothing that is finished.
"""

from __future__ import annotations

import logging
import time

from rich.console import Console

from robustseg.bench import diagnostics
from robustseg.bench.assemble import assemble
from robustseg.bench.cache_format import open_cache
from robustseg.bench.config import BenchConfig
from robustseg.bench.grid import PreparedGrid, prepare
from robustseg.bench.scheduler import ComputedWork, Scheduler, SingleProcessClaims
from robustseg.engine import distributed as _dist
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore

__all__ = ["PreparedGrid", "prepare", "run_bench"]

logger = logging.getLogger(__name__)


def run_bench(
    config: BenchConfig,
    *,
    overwrite: bool = False,
    progress: bool = True,
    console: Console | None = None,
    merge: bool = False,
) -> BenchResults:
    """Run (or resume) a bench grid and write its results to ``config.out`` (the reports:
    ``robustseg.report.publish_report(results, config.out)``, as ``robustseg bench`` does).

    Under ``torchrun`` every rank calls this: trainings use DDP, evaluations are sharded,
    rank 0 alone reads the cache (its answers are broadcast) and writes. Several
    independent workers on one output directory are :mod:`robustseg.bench.workers`.

    Args:
        config: the grid (see :class:`~robustseg.bench.config.BenchConfig`).
        overwrite: replace reports of a different config in ``config.out`` (the cache is
            kept and reused where identical).
        progress: show progress bars and print the matrices.
        console: where to print (default: a new rich console).
        merge: only assemble the results from the cache (after ``--shard`` runs): nothing
            is trained or evaluated; what is not cached is listed in ``results.missing``.

    With ``strong`` (or ``diagnostics``) the gradient-masking diagnostics
    (:mod:`robustseg.bench.diagnostics`) run after the grid, in this process (workers and
    shards compute the grid only; ``merge`` reports the diagnostics already cached).

    Returns:
        The :class:`~robustseg.rundir.results.BenchResults`, also written to results.json.

    Raises:
        ConfigError: unknown names, bad arguments, or an output directory of another config.
        DataError: unreadable data.
    """
    started = time.perf_counter()
    prep = prepare(config)
    main = _dist.is_main()
    progress = progress and main
    console = console or Console(quiet=not progress)
    store = BenchStore(config.out)
    _dist.run_on_main(lambda: open_cache(store.root))  # before the cache is read
    _dist.run_on_main(lambda: store.claim(config.to_dict(), prep.config_hash, overwrite=overwrite))
    probes = diagnostics.plan(prep)  # checked before any work
    summary = ComputedWork() if merge else _compute(prep, store, progress, console, started, probes)
    if probes and not merge:
        summary.diagnostics, spent = diagnostics.run_diagnostics(
            prep, store, probes, console=console
        )
        summary.seconds["eval"] += spent
    results = _dist.run_on_main(
        lambda: _assemble(prep, store, probes, seconds=summary.seconds, started=started)
    )
    if main:
        _write_results(results, store, summary)
        line = _reuse_line(prep, summary, results)
        logger.info("%s", line)
        console.print(line)
    _dist.barrier()
    return results


def _compute(
    prep: PreparedGrid,
    store: BenchStore,
    progress: bool,
    console: Console,
    started: float,
    probes: list[diagnostics.Probe],
) -> ComputedWork:
    """Train and evaluate what is not cached (one process: a board that never contends)."""
    scheduler = Scheduler(prep, store, SingleProcessClaims(), progress=progress, console=console)
    written = [0]

    def snapshot() -> None:  # results.json follows the run, training by training
        summary = scheduler.summary
        done = len(summary.trained) + len(summary.cells) + len(summary.galleries)
        if done > written[0]:
            partial = _assemble(prep, store, probes, seconds=summary.seconds, started=started)
            store.write_results(partial)
            written[0] = done

    scheduler.on_training_walked = snapshot
    return scheduler.run()


def _assemble(
    prep: PreparedGrid,
    store: BenchStore,
    probes: list[diagnostics.Probe],
    *,
    seconds: dict[str, float],
    started: float,
) -> BenchResults:
    """The results of the cache, with the gradient-masking diagnostics cached so far."""
    results = assemble(prep, store, seconds=seconds, started=started)
    return diagnostics.attach_diagnostics(prep, store, results, probes) if probes else results


def _reuse_line(prep: PreparedGrid, summary: ComputedWork, results: BenchResults) -> str:
    """What this run computed and what it took from the cache, in one line."""
    trainings = len(prep.trainings())
    cells = trainings * len(prep.cell_plan())
    if results.missing:
        return f"{len(results.missing)} cells missing from the cache (see results.json)"
    if not summary.trained and not summary.cells:
        return f"all {trainings} trainings and {cells} cells reused from the cache"
    return (
        f"trained {len(summary.trained)} of {trainings} and evaluated {len(summary.cells)} "
        f"of {cells} cells; the rest reused from the cache"
    )


def _write_results(results: BenchResults, store: BenchStore, summary: ComputedWork) -> None:
    """Write results.json, unless this run computed nothing and it holds these results.

    A run that changed the cache also drops the reports' key, so that publishing draws
    them again (a gallery or a training log can change without the results changing).
    """
    computed = summary.trained or summary.cells or summary.galleries or summary.diagnostics
    if computed:
        store.forget_reports()
    elif store.holds_results(results):
        return
    store.write_results(results)
