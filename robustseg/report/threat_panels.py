"""The threat-family panels of report.html: tables, the patch images and corruption bars.

One panel per family other than L-p present in the results (universal, patch, corruption),
each with its tables (:mod:`robustseg.report.threats`). The patch panel shows, for the main
model (the first) and the ``none`` defense (else the first), each patch attack's patch as
printed and the first test scenes with it placed, at the largest area, read from the cache
(``cache/cells/<cell-hash>.patch.png`` / ``.scenes.png``); the corruption panel draws the
mIoU per corruption as bars (with matplotlib).
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field
from pathlib import Path

from robustseg.bench.results import BenchResults
from robustseg.bench.store import BenchStore
from robustseg.report import plots
from robustseg.report._tables import MatrixTable, family_matrix_table
from robustseg.report.threats import FAMILY_TITLES, family_tables

__all__ = ["PatchImage", "ThreatPanel", "threat_panels"]


@dataclass
class PatchImage:
    """A cached PNG of a patch cell, as a ``data:`` URI."""

    uri: str
    alt: str
    css: str


@dataclass
class ThreatPanel:
    """One family's panel of the page."""

    family: str
    title: str
    tables: list[MatrixTable]
    images: list[PatchImage] = field(default_factory=list)
    chart: plots.Chart | None = None


def _uri(path: Path) -> str | None:
    try:
        return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")
    except OSError:
        return None


def patch_images(results: BenchResults, out: Path) -> list[PatchImage]:
    """The patch and the scenes of each patch attack of the main model, at the largest area
    (cells whose images are not cached are left out)."""
    areas = results.columns("patch")
    if not results.models or not areas:
        return []
    model = results.models[0]
    defense = "none" if "none" in results.defenses else results.defenses[0]
    store = BenchStore(out)
    images = []
    for attack in results.threats.get("patch", []):
        cell = results.family_cell(model, defense, attack, "patch", areas[-1])
        if cell is None:
            continue
        what = f"{attack}, area {areas[-1]:g}, {model} / {defense}"
        for path, alt, css in (
            (store.patch_png(cell.cell_hash), f"the patch {what}, as printed", "patch-image"),
            (store.scenes_png(cell.cell_hash), f"test scenes with the patch {what}", "scenes"),
        ):
            uri = _uri(path)
            if uri is not None:
                images.append(PatchImage(uri, alt, css))
    return images


def _bars(results: BenchResults) -> plots.Chart | None:
    if not plots.available() or not any(c.family == "corruption" for c in results.cells):
        return None
    fig = plots.corruption_bars_figure(results)
    return plots.chart(fig, "mIoU per corruption and defense (the values are in the tables)")


def threat_panels(results: BenchResults, out: Path, *, colours: bool) -> list[ThreatPanel]:
    """The panels of the families other than L-p, in report order."""
    panels = []
    for family in results.families:
        if family == "lp":
            continue
        tables = [
            family_matrix_table(table, colours=colours)
            for model in results.models
            for table in family_tables(results, model, family)
        ]
        panel = ThreatPanel(family, FAMILY_TITLES[family], tables)
        if family == "patch":
            panel.images = patch_images(results, out)
        if family == "corruption":
            panel.chart = _bars(results)
        panels.append(panel)
    return panels
