"""A large grid (thousands of cells) stays readable: ``robustseg show`` prints a summary,
``--all`` every table, filters a part; matrix.md gets a table of contents and sections;
the charts get one panel per model; report.html an overview and collapsed sections.

The results are built directly (no bench run)."""

from __future__ import annotations

import io
import json
import re
from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest
from cli_exit import cli_exit_code as _exit_code
from report_factory import component, make_results
from rich.console import Console

from robustseg.errors import UnknownNameError
from robustseg.report import markdown, matrix_markdown, print_matrices, print_results
from robustseg.report.overview import (
    FULL_LINES_LIMIT,
    defense_means,
    eps_columns,
    is_large,
    worst_cells,
)
from robustseg.report.selection import select
from robustseg.rundir.results import BenchResults

MODELS = ("m0", "m1", "m2")
DEFENSES = ("none", "at", "mixed-at", "hidden-at(lam=0.1)", "hidden-at(lam=1)", "trades")
ATTACKS = ("fgsm", "pgd", "bim", "segpgd", "cospgd", "apgd", "worst-case")
EPS = (0.0, *[0.002 * k for k in range(1, 13)])


def _miou(m: int, d: int, a: int, e: int) -> float:
    """A distinct score per cell, falling with eps (so every printed value is its own)."""
    return round(0.9 - 0.05 * e - 0.003 * a - 0.0007 * d - 0.0001 * m, 4)


def large_results() -> BenchResults:
    """3 models x 6 defenses x 7 L-p rows x 13 eps: 1,638 cells."""
    scores = {
        (model, defense, attack, eps): _miou(m, d, a, e)
        for m, model in enumerate(MODELS)
        for d, defense in enumerate(DEFENSES)
        for a, attack in enumerate(ATTACKS)
        for e, eps in enumerate(EPS)
        if eps > 0 or a == 0
    }
    return make_results(
        scores,
        models=[component(m) for m in MODELS],
        defenses=[component(d) for d in DEFENSES],
        attacks=[component(a) for a in ATTACKS[:-1]],
        eps=EPS,
    )


def _small() -> BenchResults:
    scores = {
        ("segformer", d, "pgd", e): 0.8 - e - 0.01 * i
        for i, d in enumerate(("none", "at"))
        for e in (0.0, 0.01, 0.03)
    }
    return make_results(scores)


def _printed(results: BenchResults, width: int = 100, **options: bool) -> str:
    console = Console(record=True, width=width, file=io.StringIO())
    print_results(results, console, **options)
    return console.export_text()


def _rows(text: str) -> set[tuple[str, ...]]:
    """Every row of every printed table, as its cells."""
    return {
        tuple(cell.strip() for cell in line.strip("│ ").split("│"))
        for line in text.splitlines()
        if line.startswith("│")
    }


def test_a_small_grid_prints_every_table_as_before() -> None:
    small = _small()
    assert not is_large(small)
    console = Console(record=True, width=100, file=io.StringIO())
    print_matrices(small, console)
    assert _printed(small) == console.export_text()


def test_the_summary_of_a_large_grid_fits_a_few_screens() -> None:
    results = large_results()
    assert len(results.cells) == 1638 and is_large(results)
    full = _printed(results, full=True)
    summary = _printed(results)
    assert len(full.splitlines()) > FULL_LINES_LIMIT
    assert len(summary.splitlines()) <= 110
    assert max(map(len, summary.splitlines())) <= 100  # the tables fit the width
    assert "3 models x 6 defenses x 7 L-p rows (6 attacks + worst-case) x 13 eps" in summary
    assert "1638 cells (complete)" in summary and "--all" in summary
    assert "Mean mIoU per defense, over the models" in summary
    words = " ".join(summary.split())  # rich wraps long lines
    for model in MODELS:  # the robust matrix of each model, thinned to the width
        assert re.search(rf"{model} / worst-case: robust mIoU [^(]*\(\d+ of 13 eps columns", words)
    worst = worst_cells(results)[0]
    assert worst.key == "m2/trades/apgd/0.024" and worst.key in summary
    assert "the worst case of fgsm, pgd" in words  # the headline


def test_show_all_prints_every_value() -> None:
    results = large_results()
    rows = _rows(_printed(results, width=200, full=True))
    for model in MODELS:
        for attack in ATTACKS:
            _, _, values = results.matrix(model, attack)
            for defense, row in zip(DEFENSES, values, strict=True):
                assert (defense, *[f"{v:.3f}" for v in row]) in rows, (model, attack, defense)


def test_eps_columns_keep_clean_main_and_largest() -> None:
    eps = list(EPS)
    shown = eps_columns(eps, 5)
    assert len(shown) == 5 and shown[0] == 0 and shown[-1] == 12
    assert eps.index(0.01) in shown
    assert eps_columns(eps[:4], 5) == [0, 1, 2, 3]


def test_a_part_holds_the_same_values_and_unknown_labels_are_named() -> None:
    results = large_results()
    part = select(results, models=["m1"], defenses=["at", "none"], attacks=["pgd", "worst-case"])
    assert part.models == ["m1"] and part.defenses == ["none", "at"]
    assert part.attacks == ["pgd", "worst-case"]
    assert not is_large(part)
    for attack in part.attacks:
        assert part.matrix("m1", attack)[2] == results.matrix("m1", attack)[2][:2]
    text = _printed(part, width=200)
    assert "m1 / pgd: mIoU" in text and "m0 /" not in text and "fgsm:" not in text
    with pytest.raises(UnknownNameError, match="Did you mean 'hidden-at"):
        select(results, defenses=["hidden-at"])


def test_show_cli_summary_all_and_filters(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "results.json").write_text(json.dumps(large_results().to_dict()))
    assert _exit_code(["show", str(tmp_path)]) == 0
    summary = capsys.readouterr().out
    assert _exit_code(["show", str(tmp_path), "--all"]) == 0
    everything = capsys.readouterr().out
    assert _exit_code(["show", str(tmp_path), "--model", "m0", "--attack", "apgd"]) == 0
    part = capsys.readouterr().out
    assert "Mean mIoU per defense" in summary and "Mean mIoU per defense" not in everything
    assert len(summary.splitlines()) * 5 < len(everything.splitlines())
    assert "m0 / apgd: mIoU" in part and "m1 /" not in part and "m0 / pgd" not in part
    assert _exit_code(["show", str(tmp_path), "--model", "m9"]) == 1
    assert "Unknown model (--model) 'm9'" in capsys.readouterr().err


def test_markdown_of_a_large_grid_has_contents_sections_and_every_table(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    results = large_results()
    text = matrix_markdown(results)
    headings = [line for line in text.splitlines() if line.startswith("#")]
    anchors = set(re.findall(r"\]\(#([^)]+)\)", text))
    slugs = {markdown._slug(h.lstrip("# ")) for h in headings}
    assert "## Contents" in headings and "## Summary" in headings
    assert [f"## Model {m}" for m in MODELS] == [h for h in headings if h.startswith("## Model")]
    assert anchors and anchors <= slugs  # every entry of the contents links to a heading
    assert "| defense | clean | worst-case @ 0.01 | L-p mean |" in text
    # Nothing lost: every table line of the flat rendering is in the sectioned one.
    monkeypatch.setattr(markdown, "is_large", lambda _: False)
    flat = matrix_markdown(results)
    table_lines = Counter(line for line in flat.splitlines() if line.startswith("| "))
    assert table_lines.total() > 400
    assert not table_lines - Counter(text.splitlines())


def test_markdown_of_a_small_grid_has_no_contents() -> None:
    text = matrix_markdown(_small())
    assert "## Contents" not in text and "## segformer / pgd: mIoU" in text


def test_charts_of_a_large_grid_have_one_panel_per_model() -> None:
    pytest.importorskip("matplotlib")
    from robustseg.report.html import grid_charts
    from robustseg.report.plots_summary import envelope_figure, robust_heatmap_figure

    results = large_results()
    heatmap = robust_heatmap_figure(results)
    panels = [ax for ax in heatmap.axes if ax.get_title()]
    assert [ax.get_title() for ax in panels] == [f"{m} / worst-case: mIoU" for m in MODELS]
    curves = envelope_figure(results)
    for ax in [ax for ax in curves.axes if ax.get_title()]:
        assert len(ax.lines) == len(DEFENSES) and len(ax.collections) == len(DEFENSES)
    charts = grid_charts(results)
    assert "one panel per model" in charts["heatmap.png"][0].alt


def test_report_html_of_a_large_grid_has_an_overview_and_collapses(tmp_path: Path) -> None:
    from robustseg.report import render_html

    large = render_html(large_results(), tmp_path, gallery_size=0, charts={})
    small = render_html(_small(), tmp_path, gallery_size=0, charts={})
    assert 'id="overview"' in large and "Mean mIoU per defense" in large
    assert large.count("<details>") == 3 and "<details>" not in small
    assert 'id="overview"' not in small
    # Collapsed, not dropped: every matrix of every attack is in the page.
    for model in MODELS:
        for attack in ATTACKS[:-1]:
            assert f'data-model="{model}" data-attack="{attack}"' in large


def test_corruptions_are_in_the_shape_and_the_mean_per_defense() -> None:
    results = large_results()
    results.config["severities"] = [1, 3]
    results.threats = {"lp": list(ATTACKS[:-1]), "corruption": ["fog"]}
    template = results.cells[0]
    for model in MODELS:
        for d, defense in enumerate(DEFENSES):
            for attack, column, kind in (("fog", 1.0, "attack"), ("fog", 3.0, "attack"),
                                         ("mean-corruption", 0.0, "mean")):  # fmt: skip
                cell = replace(template, model=model, defense=defense, attack=attack, kind=kind)
                cell.family, cell.column, cell.miou = "corruption", column, 0.5 - 0.01 * d
                results.cells.append(cell)
    assert "1 corruption attacks x 2 severities" in _printed(results, width=200)
    means = defense_means(results)
    assert means.header[-1] == "corruption mean"
    assert [row[-1] for _, row in means.rows] == pytest.approx([0.5 - 0.01 * d for d in range(6)])
