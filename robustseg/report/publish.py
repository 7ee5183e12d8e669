"""Publish the reports of a bench run: write them unless the ones in place are current.

The reports are keyed on the results (without their timing and machine) and on the code
that draws them (this package and :mod:`robustseg.rundir`): publishing again results whose
reports are in place, drawn by the same code, writes nothing, so a fully cached rerun of
``robustseg bench`` costs no plotting. The bench drops the key whenever it changes the
cache, so reports are drawn again after any new training, cell or gallery.
"""

from __future__ import annotations

import logging
from pathlib import Path

from robustseg._provenance import source_digest, stable_hash
from robustseg.report.writer import write_report
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore

__all__ = ["publish_report", "report_key"]

logger = logging.getLogger(__name__)

#: The packages whose code decides what the reports hold.
_DRAWING_PACKAGES = ("report", "rundir")


def report_key(results: BenchResults) -> str:
    """The key of the reports of ``results``: their content and the drawing code."""
    return stable_hash({"results": results.content(), "report": _drawing_source_digest()})


def publish_report(results: BenchResults, out: str | Path) -> list[Path]:
    """Write the reports of ``results`` into its bench directory ``out`` (what ``robustseg
    bench`` does after the run), unless those there are of these very results.

    Args:
        results: what :func:`~robustseg.bench.run_bench` returned (its results.json is
            already in ``out``).
        out: the bench output directory.

    Returns:
        The paths written (empty when the reports in place are current).

    Raises:
        RobustSegError: a file cannot be written.

    Example:
        >>> from robustseg.bench import BenchConfig, run_bench  # doctest: +SKIP
        >>> config = BenchConfig(out=Path("runs/x"))  # doctest: +SKIP
        >>> publish_report(run_bench(config), config.out)  # doctest: +SKIP
    """
    store = BenchStore(Path(out))
    key = report_key(results)
    if store.reports_current(key):
        logger.info("the reports in %s are current", store.root)
        return []
    written = write_report(results, store.root)
    store.record_reports(key)
    return written


def _drawing_source_digest() -> str:
    package = Path(__file__).resolve().parents[1]
    files = [
        p
        for name in _DRAWING_PACKAGES
        for p in (package / name).rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    ]
    return source_digest(files)
