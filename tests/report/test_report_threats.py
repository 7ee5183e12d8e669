"""The threat-family panels of the reports, from BenchResults built directly (fast)."""

from __future__ import annotations

import io
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from report_factory import _cell, component, make_results
from rich.console import Console

from robustseg.report import print_matrices
from robustseg.report.html import render_html
from robustseg.report.markdown import matrix_markdown
from robustseg.report.threats import family_tables
from robustseg.rundir.records import MEAN_CORRUPTION, PATCH_WORST
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore

PATCHES = ("patch-o2f", "patch-f2o")


def family_results(*, drop: tuple[str, str, float] | None = None) -> BenchResults:
    """pgd at eps 0 / 0.01; two patch goals at areas 0.02, 0.1; fog and rain at severities
    1 and 3 (mIoU: a distinct number per cell); ``drop`` leaves one cell out."""
    scores = {("segformer", d, "pgd", e): m for d, base in (("none", 0.8), ("at", 0.7))
              for e, m in ((0.0, base), (0.01, base - 0.3))}  # fmt: skip
    results = make_results(scores, attacks=(component("pgd"),), eps=(0.0, 0.01))
    results.config["patch_areas"] = [0.02, 0.1]
    results.config["severities"] = [1, 3]
    results.threats = {"lp": ["pgd"], "patch": list(PATCHES), "corruption": ["fog", "rain"]}
    rows = [("patch", a, c) for a in (*PATCHES, PATCH_WORST) for c in (0.02, 0.1)]
    rows += [("corruption", a, float(s)) for a in ("fog", "rain", MEAN_CORRUPTION) for s in (1, 3)]
    rows.append(("corruption", MEAN_CORRUPTION, 0.0))
    for defense, base in (("none", 0.6), ("at", 0.5)):
        for i, (family, attack, column) in enumerate(rows):
            if (defense, attack, column) == drop:
                continue
            cell = _cell("segformer", defense, attack, 1.0, round(base - 0.01 * i, 6))
            results.cells.append(
                replace(
                    cell, family=family, column=column, cell_hash=f"{defense}-{attack}-{column:g}"
                )
            )
    return results


def test_family_tables_put_clean_first_and_each_column_after() -> None:
    results = family_results()
    patch = family_tables(results, "segformer", "patch")
    titles = [t.title.split(": ")[0] for t in patch]
    assert titles == [f"segformer / {a}" for a in (*PATCHES, PATCH_WORST) for _ in range(2)]
    first = patch[0]
    assert first.header == ["clean", "area 0.02", "area 0.1"] and first.metric == "miou"
    assert first.rows[0] == ("none", [0.8, 0.6, 0.59])  # clean, then the two areas
    assert patch[1].metric == "obstacle_as_free" and patch[1].lower_is_better
    corruption = family_tables(results, "segformer", "corruption")
    mean = corruption[0]
    assert mean.header == ["clean", "severity 1", "severity 3", "all severities"]
    assert mean.rows[1][1] == [0.7, 0.4, 0.39, 0.38]
    per = corruption[1]
    assert per.header == ["clean", "fog", "rain"]
    assert per.rows[0][1] == [0.8, pytest.approx((0.54 + 0.53) / 2), pytest.approx(0.515)]
    assert family_tables(results, "segformer", "lp") == []


def test_a_missing_cell_is_missing_in_the_table_and_in_the_page(tmp_path: Path) -> None:
    results = family_results(drop=("none", "patch-f2o", 0.1))
    table = family_tables(results, "segformer", "patch")[2]
    assert table.attack == "patch-f2o" and table.rows[0][1][-1] is None
    html = render_html(results, tmp_path)
    assert "segformer/none/patch-f2o/area=0.1" in html
    # A corruption mean over a missing severity is no number.
    rain = family_results(drop=("at", "rain", 3.0))
    per = family_tables(rain, "segformer", "corruption")[1]
    assert per.rows[1][1][2] is None


def test_the_page_embeds_the_cached_patch_and_scenes_of_the_main_model(tmp_path: Path) -> None:
    results = family_results()
    store = BenchStore(tmp_path)
    store.cells.mkdir(parents=True)
    cell = "none-patch-o2f-0.1"
    patch = np.full((6, 6, 3), 128, dtype=np.uint8)
    Image.fromarray(patch).save(store.patch_png(cell))
    Image.fromarray(np.zeros((8, 32, 3), dtype=np.uint8)).save(store.scenes_png(cell))
    # The cell's record lists its images with their digests, as the bench writes it.
    images = [store.patch_png(cell), store.scenes_png(cell)]
    store.write_cell(cell, {"num_images": 1}, np.eye(2, dtype=np.int64)[None], images)
    html = render_html(results, tmp_path)
    for family in ("patch", "corruption"):
        assert f'id="threat-{family}"' in html
    assert 'id="threat-universal"' not in html  # no universal attack
    assert html.count('class="patch-image"') == 1 and html.count('class="scenes"') == 1
    assert "the patch patch-o2f, area 0.1, segformer / none, as printed" in html
    assert 'data-attack="patch-f2o"' in html and 'data-attack="mean-corruption"' in html
    # A damaged image is left out (its cell does not verify), never shown as it is.
    store.scenes_png(cell).write_bytes(store.scenes_png(cell).read_bytes()[:-8])
    html = render_html(results, tmp_path)
    assert html.count('class="patch-image"') == 0 and html.count('class="scenes"') == 0


def test_markdown_and_terminal_have_a_section_per_family() -> None:
    results = family_results()
    markdown = matrix_markdown(results)
    assert "## Adversarial patches (fitted on the training split)" in markdown
    assert "| none | **0.800** | **0.600** | **0.590** |" in markdown
    assert "## Natural corruptions" in markdown and "| defense | clean | fog | rain |" in markdown
    buffer = io.StringIO()
    print_matrices(results, Console(file=buffer, width=160))
    printed = buffer.getvalue()
    assert "Adversarial patches" in printed and "all severities" in printed
    assert "segformer / worst-case:patch: mIoU" in printed


def test_results_without_families_draw_no_family_panel(tmp_path: Path) -> None:
    plain = make_results({("segformer", "none", "pgd", 0.0): 0.8}, eps=(0.0,))
    assert plain.families == ["lp"]
    assert "threat-" not in render_html(plain, tmp_path)
    assert "Adversarial patches" not in matrix_markdown(plain)
