"""The chart of the ``certified`` panel: certified scores against the L2 radius, per defense.

One row of three panels per (model, sigma), at most :data:`MAX_ROWS` rows (the tables hold
every value): certified mIoU, certified obstacle-as-free rate (with a free-space class) and
abstain rate against the radius, one line per defense.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from robustseg.report.plots import _draw_lines, _plain
from robustseg.rundir.results import BenchResults

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["MAX_ROWS", "certified_figure"]

#: The most (model, sigma) rows the chart draws.
MAX_ROWS = 6
_PANELS = (
    ("certified_miou", "certified mIoU"),
    ("certified_obstacle_as_free", "certified obstacle-as-free"),
    ("abstain_rate", "abstain rate"),
)


def certified_figure(results: BenchResults) -> Figure:
    """The certified scores against the radius (see the module).

    Args:
        results: bench results with certified records (a missing value draws no point).

    Returns:
        The figure.
    """
    from matplotlib.figure import Figure

    pairs = [(m, s) for m in results.models for s in results.certified_sigmas][:MAX_ROWS]
    rate = any(c.certified_obstacle_as_free is not None for c in results.certified)
    panels = [p for p in _PANELS if rate or p[0] != "certified_obstacle_as_free"]
    fig = Figure(figsize=(4.2 * len(panels), 3.2 * max(1, len(pairs))), layout="constrained")
    axes = fig.subplots(max(1, len(pairs)), len(panels), squeeze=False)
    for row, (model, sigma) in zip(axes, pairs, strict=False):
        for ax, (metric, what) in zip(row, panels, strict=True):
            series = {}
            for defense in results.defenses:
                points = []
                for radius in results.radii:
                    cell = results.certified_cell(model, defense, sigma, radius)
                    value = None if cell is None else getattr(cell, metric)
                    if value is not None and value == value:
                        points.append((radius, float(value)))
                series[defense] = points
            _draw_lines(ax, series)
            ax.set(xlabel="L2 radius (pixel space)", ylabel=what, ylim=(0, 1))
            ax.set_title(_plain(f"{model} / sigma={sigma:g}: {what}"), fontsize=9)
    return fig
