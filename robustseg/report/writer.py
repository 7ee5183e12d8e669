"""Write a bench run's report files, from its results or again from its directory."""

from __future__ import annotations

import logging
from pathlib import Path

from robustseg._atomic import atomic_write_bytes, atomic_write_text
from robustseg.errors import ConfigError
from robustseg.report.html import grid_charts, render_html
from robustseg.report.markdown import matrix_csv, matrix_markdown
from robustseg.rundir.layout import RunDir
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore

__all__ = ["REPORT_FILES", "load_results", "rebuild_report", "write_report"]

logger = logging.getLogger(__name__)

#: Every file the report writes into the bench directory (the bench writes results.json).
REPORT_FILES = ("report.html", "matrix.md", "matrix.csv", "heatmap.png", "curves.png")


def write_report(
    results: BenchResults, out: Path, *, gallery_size: int | None = None
) -> list[Path]:
    """Write report.html, matrix.md, matrix.csv, heatmap.png and curves.png into ``out``.

    Every file is written atomically. The PNG plots need matplotlib (the ``plot`` extra);
    without it they are skipped with a warning and the page says why it has no charts. A run
    without a finished cell has no plots either. Nothing is recomputed: the gallery and the
    training curves are read from ``out/cache``.

    Args:
        results: the bench results (finished or partial).
        out: the bench output directory.
        gallery_size: at most this many images per defense in the gallery (0: no gallery;
            ``None``: all that are cached).

    Returns:
        The paths written.

    Raises:
        ConfigError: ``gallery_size`` is not an int >= 0.
        RobustSegError: a file cannot be written.
    """
    out, run_dir = Path(out), RunDir(out)
    drawn = grid_charts(results)
    if not drawn and results.cells:
        logger.warning("matplotlib is not installed: heatmap.png and curves.png are skipped")
    charts = {name: chart for name, (chart, _) in drawn.items()}
    html = render_html(results, out, gallery_size=gallery_size, charts=charts)
    written = [
        atomic_write_text(run_dir.report_file("matrix.csv"), matrix_csv(results)),
        atomic_write_text(run_dir.report_file("matrix.md"), matrix_markdown(results)),
        *[atomic_write_bytes(run_dir.report_file(name), png) for name, (_, png) in drawn.items()],
        atomic_write_text(run_dir.report_file("report.html"), html),
    ]
    logger.info("wrote the report %s", written[-1])
    return written


def load_results(path: str | Path) -> tuple[BenchResults, Path]:
    """The results of a bench directory and the directory itself.

    A run stopped before its first result has only ``bench.json``: its results are the
    config with nothing finished (a report of it lists everything as missing).

    Args:
        path: a ``robustseg bench --out`` directory, or its ``results.json``.

    Returns:
        ``(results, directory)``.

    Raises:
        ConfigError: ``path`` does not exist, is another file, or holds no readable result.
    """
    store = BenchStore(RunDir.of(path).root)
    if store.results_json.exists() or not store.bench_json.exists():
        return BenchResults.load(store.results_json), store.root
    claimed = store.claimed_config()
    try:
        results = BenchResults(config=claimed["config"], config_hash=claimed["config_hash"])
    except KeyError as exc:
        raise ConfigError(f"Cannot read {store.bench_json}: no {exc}") from None
    return results, store.root


def rebuild_report(path: str | Path, *, gallery_size: int | None = None) -> list[Path]:
    """Write the report of a bench directory again (what ``robustseg report DIR`` does).

    Args:
        path: a ``robustseg bench --out`` directory (finished or partial), or its
            ``results.json``.
        gallery_size: see :func:`write_report`.

    Returns:
        The paths written.

    Raises:
        ConfigError: see :func:`load_results`; a bad ``gallery_size``.

    Example:
        >>> from robustseg.report import rebuild_report
        >>> rebuild_report("robustseg-runs/quick/results.json")  # doctest: +SKIP
        [PosixPath('robustseg-runs/quick/matrix.csv'), ...]
    """
    results, directory = load_results(path)
    return write_report(results, directory, gallery_size=gallery_size)
