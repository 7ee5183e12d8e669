"""The bench report: report.html, matrix.md, matrix.csv and the plots of a bench run.

The report reads a :class:`~robustseg.rundir.results.BenchResults` (and the galleries and
training logs cached in the bench directory) and never runs a model. :func:`write_report`
writes every report file of a run; :func:`publish_report` writes them unless those in place
are current (what ``robustseg bench`` does after the run); :func:`rebuild_report` writes
them again from a bench directory (``robustseg report DIR``). Charts need matplotlib (the
``plot`` extra); without it the tables, gallery and notes are still written.

Example:
    >>> from pathlib import Path
    >>> from robustseg.rundir.results import BenchResults
    >>> from robustseg.report import write_report
    >>> results = BenchResults.load("robustseg-runs/quick")  # doctest: +SKIP
    >>> write_report(results, Path("robustseg-runs/quick"))  # doctest: +SKIP
"""

from robustseg.report.best import best_per_column, marked_matrix
from robustseg.report.headline import headline
from robustseg.report.html import render_html
from robustseg.report.markdown import matrix_csv, matrix_markdown
from robustseg.report.publish import publish_report
from robustseg.report.terminal import print_matrices
from robustseg.report.terminal_summary import print_results, print_summary
from robustseg.report.writer import REPORT_FILES, load_results, rebuild_report, write_report

__all__ = [
    "REPORT_FILES",
    "best_per_column",
    "headline",
    "load_results",
    "marked_matrix",
    "matrix_csv",
    "matrix_markdown",
    "print_matrices",
    "print_results",
    "print_summary",
    "publish_report",
    "rebuild_report",
    "render_html",
    "write_report",
]
