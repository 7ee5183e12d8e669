"""The charts of a large grid (:func:`~robustseg.report.overview.is_large`): one panel per
model instead of one per (model, attack), so a grid of many attacks stays a chart to read.

- :func:`robust_heatmap_figure` (``heatmap.png``): per model the robust matrix (the
  ``worst-case`` row, or the only attack), defenses by eps;
- :func:`envelope_figure` (``curves.png``): per model and defense the robust mIoU against
  eps, with a band from the lowest to the highest mIoU of the single attacks at each eps.

Every value of every attack stays in the tables (matrix.md, matrix.csv, report.html). Like
:mod:`robustseg.report.plots`, this needs matplotlib.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from robustseg.report.headline import robust_attack
from robustseg.report.plots import CMAP, cell_colours
from robustseg.rundir.labels import eps_label
from robustseg.rundir.records import WORST_CASE
from robustseg.rundir.results import BenchResults

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["envelope_figure", "robust_heatmap_figure"]

#: Above this many values in a panel the heatmap prints none (the colours still tell).
_MAX_PRINTED = 400


def _model_panels(results: BenchResults, width: float, height: float) -> tuple[Figure, list[Axes]]:
    """A figure with one panel per model, two columns, unused panels hidden."""
    from matplotlib.figure import Figure

    count = max(1, len(results.models))
    cols = min(2, count)
    rows = math.ceil(count / cols)
    fig = Figure(figsize=(width * cols, height * rows), layout="constrained")
    axes = list(fig.subplots(rows, cols, squeeze=False).flat)
    for ax in axes[len(results.models) :]:
        ax.axis("off")
    return fig, axes[: len(results.models)]


def _plain(text: str) -> str:
    return text.replace("$", r"\$")


def robust_heatmap_figure(results: BenchResults) -> Figure:
    """Per model, the robust matrix as a heatmap (values printed where they fit)."""
    attack = robust_attack(results) or WORST_CASE
    fig, axes = _model_panels(
        results, 0.6 * len(results.eps) + 3, 0.35 * len(results.defenses) + 1.8
    )
    for ax, model in zip(axes, results.models, strict=True):
        names, eps, values = results.matrix(model, attack)
        data = [[math.nan if v is None else v for v in row] for row in values]
        image = ax.imshow(data, vmin=0, vmax=1, cmap=CMAP, aspect="auto")
        ax.set_xticks(range(len(eps)), [eps_label(e) for e in eps], rotation=45, ha="right")
        ax.set_yticks(range(len(names)), [_plain(n) for n in names])
        ax.set_xlabel("eps (pixel space)")
        ax.set_title(_plain(f"{model} / {attack}: mIoU"))
        if len(eps) * len(names) <= _MAX_PRINTED:
            for i, row in enumerate(values):
                for j, value in enumerate(row):
                    colour = cell_colours(value)[1] if value is not None else "#000"
                    text = "-" if value is None else f"{value:.2f}"
                    ax.text(j, i, text, ha="center", va="center", color=colour, fontsize=6)
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    return fig


def _band(
    results: BenchResults, model: str, defense: str
) -> tuple[list[float], list[float], list[float]]:
    """``(eps, lowest, highest)`` mIoU over the single L-p attacks, where any is present."""
    singles = [a for a in results.attacks if a != WORST_CASE]
    xs, low, high = [], [], []
    for eps in results.eps:
        scores = [
            c.miou
            for a in singles
            if (c := results.cell(model, defense, a, eps)) is not None and not math.isnan(c.miou)
        ]
        if scores:
            xs.append(eps)
            low.append(min(scores))
            high.append(max(scores))
    return xs, low, high


def envelope_figure(results: BenchResults) -> Figure:
    """Per model, one line per defense (the robust row against eps) and its band over the
    single attacks."""
    attack = robust_attack(results) or WORST_CASE
    fig, axes = _model_panels(results, 6.0, 4.0)
    for ax, model in zip(axes, results.models, strict=True):
        names, eps, values = results.matrix(model, attack)
        for i, (name, row) in enumerate(zip(names, values, strict=True)):
            colour = f"C{i % 10}"
            points = [(e, v) for e, v in zip(eps, row, strict=True) if v is not None]
            if points:
                xs, ys = zip(*points, strict=True)
                ax.plot(xs, ys, color=colour, marker=".", label=_plain(name))
            band = _band(results, model, name)
            if len(results.attacks) > 1 and band[0]:
                ax.fill_between(band[0], band[1], band[2], color=colour, alpha=0.12, lw=0)
        ax.set(xlabel="eps (pixel space)", ylabel="mIoU", ylim=(0, 1))
        ax.set_title(_plain(f"{model} / {attack} (band: the single attacks)"))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    return fig
