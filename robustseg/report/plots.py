"""Every chart of the report, drawn with matplotlib (the optional ``plot`` extra).

Figures are built with :class:`matplotlib.figure.Figure` directly (no pyplot, no global
backend switch) and exported as PNG bytes (``heatmap.png``, ``curves.png``) or as SVG text
for inlining in ``report.html``. The colour of a table cell comes from the same colormap as
the heatmap. Every function but :func:`available` needs matplotlib: ask it first.
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from robustseg.rundir.labels import eps_label
from robustseg.rundir.results import BenchResults

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "CMAP",
    "Chart",
    "available",
    "cell_colours",
    "chart",
    "corruption_bars_figure",
    "curves_figure",
    "heatmap_figure",
    "line_figure",
    "png_bytes",
    "scale_gradient",
    "svg_text",
]

#: The colormap of the heatmap and of the table cells (perceptually uniform).
CMAP = "viridis"
_MARKERS = ("o", "s", "D", "^", "v", "P")
_SVG_RC: dict[str, Any] = {"svg.fonttype": "none", "svg.hashsalt": "robustseg"}
_NO_METADATA = {"Creator": None, "Date": None, "Format": None, "Type": None}


@dataclass
class Chart:
    """A chart of the page: inline SVG and the text alternative that describes it."""

    svg: str
    alt: str


def available() -> bool:
    """Whether matplotlib can be imported (``pip install 'robustseg[plot]'``)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def _plain(text: str) -> str:
    """``text`` with ``$`` escaped, so a label is never parsed as mathtext."""
    return text.replace("$", r"\$")


def _panels(results: BenchResults, width: float, height: float) -> tuple[Figure, list[Axes]]:
    """A figure with one panel per (model, attack), two columns, unused panels hidden."""
    from matplotlib.figure import Figure

    count = len(results.models) * len(results.attacks)
    cols = max(1, min(2, count))
    rows = max(1, math.ceil(count / cols))
    fig = Figure(figsize=(width * cols, height * rows), layout="constrained")
    axes = list(fig.subplots(rows, cols, squeeze=False).flat)
    for ax in axes[count:]:
        ax.axis("off")
    return fig, axes[:count]


def _pairs(results: BenchResults) -> list[tuple[str, str]]:
    return [(m, a) for m in results.models for a in results.attacks]


def heatmap_figure(results: BenchResults) -> Figure:
    """One heatmap panel per (model, attack): defenses by eps, coloured by mIoU, values printed.

    Args:
        results: the bench results (missing cells are left blank and printed ``-``).

    Returns:
        The figure.
    """
    fig, axes = _panels(results, 1.3 * len(results.eps) + 2, 0.55 * len(results.defenses) + 1.6)
    for ax, (model, attack) in zip(axes, _pairs(results), strict=True):
        names, eps, values = results.matrix(model, attack)
        data = [[math.nan if v is None else v for v in row] for row in values]
        image = ax.imshow(data, vmin=0, vmax=1, cmap=CMAP, aspect="auto")
        ax.set_xticks(range(len(eps)), [eps_label(e) for e in eps])
        ax.set_yticks(range(len(names)), [_plain(n) for n in names])
        ax.set_xlabel("eps (pixel space)")
        ax.set_title(_plain(f"{model} / {attack}: mIoU"))
        for i, row in enumerate(values):
            for j, value in enumerate(row):
                text = "-" if value is None else f"{value:.2f}"
                colour = cell_colours(value)[1] if value is not None else "#000"
                ax.text(j, i, text, ha="center", va="center", color=colour, fontsize=8)
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    return fig


def curves_figure(results: BenchResults) -> Figure:
    """mIoU against eps, one line per defense, one panel per (model, attack).

    Args:
        results: the bench results (missing cells are left out of a line).

    Returns:
        The figure.
    """
    fig, axes = _panels(results, 5.2, 3.6)
    for ax, (model, attack) in zip(axes, _pairs(results), strict=True):
        names, eps, values = results.matrix(model, attack)
        series = {
            name: [(e, v) for e, v in zip(eps, row, strict=True) if v is not None]
            for name, row in zip(names, values, strict=True)
        }
        _draw_lines(ax, series)
        ax.set(xlabel="eps (pixel space)", ylabel="mIoU", ylim=(0, 1))
        ax.set_title(_plain(f"{model} / {attack}"))
    return fig


def corruption_bars_figure(results: BenchResults) -> Figure:
    """mIoU per corruption (the mean over the severities), clean first, one bar per
    defense; one panel per model.

    Args:
        results: bench results with corruption cells (a missing value draws no bar).

    Returns:
        The figure.
    """
    from matplotlib.figure import Figure

    from robustseg.report.threats import per_corruption_table

    names = ["clean", *results.threats.get("corruption", [])]
    defenses = results.defenses
    fig = Figure(
        figsize=(max(5.0, 0.35 * len(names) * len(defenses) + 2), 3.6 * len(results.models)),
        layout="constrained",
    )
    width = 0.8 / max(1, len(defenses))
    for ax, model in zip(
        fig.subplots(len(results.models), 1, squeeze=False).flat, results.models, strict=True
    ):
        for i, (defense, values) in enumerate(per_corruption_table(results, model).rows):
            xs = [
                j + (i - (len(defenses) - 1) / 2) * width
                for j, v in enumerate(values)
                if v is not None
            ]
            ax.bar(xs, [v for v in values if v is not None], width, label=_plain(defense))
        ax.set_xticks(range(len(names)), [_plain(n) for n in names], rotation=30, ha="right")
        ax.set(ylabel="mIoU", ylim=(0, 1))
        ax.set_title(_plain(f"{model}: mIoU per corruption (mean over the severities)"))
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8)
    return fig


def line_figure(
    series: Mapping[str, Sequence[tuple[float, float]]], *, title: str, x_label: str, y_label: str
) -> Figure:
    """One panel of lines with markers (training curves: whole-number x ticks).

    Args:
        series: ``{label: [(x, y), ...]}``; empty series are left out.
        title: the panel title.
        x_label: the x axis label.
        y_label: the y axis label.

    Returns:
        The figure.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.6, 3.4))
    fig.subplots_adjust(left=0.13, right=0.97, bottom=0.15, top=0.9)  # fixed: fast to draw
    from matplotlib.ticker import MaxNLocator

    ax = fig.subplots()
    _draw_lines(ax, series)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set(xlabel=x_label, ylabel=y_label)
    ax.set_title(_plain(title))
    return fig


def _draw_lines(ax: Axes, series: Mapping[str, Sequence[tuple[float, float]]]) -> None:
    for i, (name, points) in enumerate(series.items()):
        if points:
            xs, ys = zip(*points, strict=True)
            ax.plot(xs, ys, marker=_MARKERS[i % len(_MARKERS)], label=_plain(name))
    ax.grid(alpha=0.3)
    if any(series.values()):
        ax.legend(fontsize=8)


def png_bytes(fig: Figure, *, dpi: int = 120) -> bytes:
    """The figure as PNG bytes."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def svg_text(fig: Figure) -> str:
    """The figure as an ``<svg>`` element to inline in HTML5.

    Text stays text (searchable, readable by screen readers); the XML prolog, the DOCTYPE,
    the namespace declarations and the metadata are dropped, so the page names no URL, and
    so are the ids of groups, which would repeat from one chart to the next.
    """
    import matplotlib

    buffer = io.StringIO()
    with matplotlib.rc_context(_SVG_RC):  # type: ignore[arg-type]
        fig.savefig(buffer, format="svg", metadata=_NO_METADATA)
    text = buffer.getvalue()
    text = text[text.index("<svg") :]
    text = re.sub(r'\s+xmlns(:\w+)?="[^"]*"', "", text, count=2)
    # Group ids (figure_1, axes_1, ...) repeat in every chart and nothing refers to them.
    text = re.sub(r'<g id="[^"]*"', "<g", text)
    return re.sub(r"<metadata>.*?</metadata>\s*", "", text, flags=re.DOTALL).strip()


def chart(fig: Figure, alt: str) -> Chart:
    """The figure as a :class:`Chart` with its text alternative."""
    return Chart(svg_text(fig), alt)


def _luminance(rgb: Sequence[float]) -> float:
    linear = [c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4 for c in rgb[:3]]
    return 0.2126 * linear[0] + 0.7152 * linear[1] + 0.0722 * linear[2]


def cell_colours(value: float) -> tuple[str, str]:
    """``(background, text colour)`` of a score in [0, 1] on :data:`CMAP`.

    The text is black or white, whichever contrasts more with the background (WCAG).
    """
    import matplotlib
    from matplotlib.colors import to_hex

    rgba = matplotlib.colormaps[CMAP](min(1.0, max(0.0, value)))
    return to_hex(rgba), "#000" if _luminance(rgba) > 0.179 else "#fff"


def scale_gradient(stops: int = 5) -> str:
    """A CSS ``linear-gradient`` of :data:`CMAP` (the colour scale legend of the tables)."""
    colours = [cell_colours(i / (stops - 1))[0] for i in range(stops)]
    return f"linear-gradient(90deg, {', '.join(colours)})"
