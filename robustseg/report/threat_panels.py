"""The threat-family panels of report.html: tables, the patch images and corruption bars.

One panel per family other than L-p present in the results (universal, patch, corruption),
each with its tables (:mod:`robustseg.report.threats`). The patch panel shows, for the main
model (the first) and the ``none`` defense (else the first), each patch attack's patch as
printed and the first test scenes with it placed, at the largest area, read from the cache
(``cache/cells/<cell-hash>.patch.png`` / ``.scenes.png``); the universal panel each
universal perturbation at the largest eps, amplified (``.universal.png``); an image that
does not match the digest its cell records is left out (with a warning). The corruption
panel draws the mIoU per corruption as bars (with matplotlib); the certified panel its
tables by radius (:mod:`robustseg.report.certified`) and the certified scores against the
radius (:mod:`robustseg.report.plots_certified`).
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field
from pathlib import Path

from robustseg.report import plots
from robustseg.report._tables import MatrixTable, family_matrix_table
from robustseg.report.threats import FAMILY_TITLES, family_tables, panel_families
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore

__all__ = ["PatchImage", "ThreatPanel", "cached_images", "threat_panels"]


@dataclass
class PatchImage:
    """A cached PNG of a patch cell, as a ``data:`` URI."""

    uri: str
    alt: str
    css: str


@dataclass
class ThreatPanel:
    """One family's panel of the page (``caption``: the chart's)."""

    family: str
    title: str
    tables: list[MatrixTable]
    images: list[PatchImage] = field(default_factory=list)
    chart: plots.Chart | None = None
    caption: str = ""


def _uri(path: Path) -> str | None:
    try:
        return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")
    except OSError:
        return None


def _main_row(results: BenchResults) -> tuple[str, str] | None:
    """The (model, defense) whose images a panel shows: the first model, ``none`` (else the
    first defense)."""
    if not results.models or not results.defenses:
        return None
    return results.models[0], "none" if "none" in results.defenses else results.defenses[0]


def cached_images(results: BenchResults, out: Path, family: str) -> list[PatchImage]:
    """The cached images of each attack of ``family`` (``patch``: the patch and the scenes;
    ``universal``: the amplified perturbation) of the main model at the family's largest
    column; cells whose images are not cached are left out."""
    columns = [c for c in results.columns(family) if c > 0]
    row = _main_row(results)
    if row is None or not columns:
        return []
    cache, (model, defense) = BenchStore(out), row
    column = "area" if family == "patch" else "eps"
    images = []
    for attack in results.threats.get(family, []):
        cell = results.family_cell(model, defense, attack, family, columns[-1])
        if cell is None:
            continue
        what = f"{attack}, {column} {columns[-1]:g}, {model} / {defense}"
        files = (
            [
                (cache.patch_png(cell.cell_hash), f"the patch {what}, as printed", "patch-image"),
                (cache.scenes_png(cell.cell_hash), f"test scenes with the patch {what}", "scenes"),
            ]
            if family == "patch"
            else [
                (
                    cache.universal_png(cell.cell_hash),
                    f"the perturbation {what}, amplified",
                    "patch-image",
                )
            ]
        )
        for path, alt, css in files:
            intact = cache.cell_file(cell.cell_hash, path)  # listed by the cell, verified
            uri = None if intact is None else _uri(intact)
            if uri is not None:
                images.append(PatchImage(uri, alt, css))
    return images


def _bars(results: BenchResults) -> plots.Chart | None:
    if not plots.available() or not any(c.family == "corruption" for c in results.cells):
        return None
    fig = plots.corruption_bars_figure(results)
    return plots.chart(fig, "mIoU per corruption and defense (the values are in the tables)")


def _certified_chart(results: BenchResults) -> plots.Chart | None:
    if not plots.available() or not results.certified:
        return None
    from robustseg.report.plots_certified import certified_figure

    alt = "certified mIoU, certified obstacle-as-free rate and abstain rate against the L2 radius"
    return plots.chart(certified_figure(results), alt + " (the values are in the tables)")


def threat_panels(results: BenchResults, out: Path, *, colours: bool) -> list[ThreatPanel]:
    """The panels of the families other than L-p, in report order."""
    panels = []
    for family in panel_families(results):
        tables = [
            family_matrix_table(table, colours=colours)
            for model in results.models
            for table in family_tables(results, model, family)
        ]
        panel = ThreatPanel(family, FAMILY_TITLES[family], tables)
        if family in ("patch", "universal"):
            panel.images = cached_images(results, out, family)
        if family == "corruption":
            panel.chart = _bars(results)
            panel.caption = (
                "mIoU per corruption (the mean over the severities), one bar per defense."
            )
        if family == "certified":
            panel.chart = _certified_chart(results)
            panel.caption = (
                "Certified scores against the L2 radius, one line per defense (lower bounds "
                "with probability 1 - alpha per image)."
            )
        panels.append(panel)
    return panels
