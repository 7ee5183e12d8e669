"""report.html and the report files, from BenchResults built directly (fast, no bench run)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from report_factory import component, make_gallery, make_results
from report_page import Page, decode_png, matrix_rows, parse, section_ids, unbalanced

from robustseg.report import REPORT_FILES, headline, write_report
from robustseg.rundir.gallery import save_gallery
from robustseg.rundir.records import SanityFinding
from robustseg.rundir.results import BenchResults
from robustseg.visualize import amplified_perturbation, image_to_uint8, mask_to_rgb

M = "segformer"
SCORES = {
    (M, "none", "pgd", 0.0): 0.806,
    (M, "none", "pgd", 0.01): 0.726,
    (M, "none", "pgd", 0.03): 0.400,
    (M, "at", "pgd", 0.0): 0.800,
    (M, "at", "pgd", 0.01): 0.789,
    (M, "at", "pgd", 0.03): 0.700,
}
LOG = [
    {"epoch": 1, "train": {"loss": 1.25, "adv": 0.5}, "val_miou": 0.41, "lr": 0.01, "seconds": 2},
    {"epoch": 2, "train": {"loss": 0.75, "adv": 0.25}, "val_miou": 0.52, "lr": 0.005, "seconds": 2},
]


def _results(**kwargs: Any) -> BenchResults:
    results = make_results(SCORES, **kwargs)
    results.sanity = [SanityFinding("warning", "monotone", "mIoU rose with eps for at")]
    results.versions = {"robustseg": "0.1.0", "torch": "2.5.1"}
    results.machine = {"cpu_count": 2, "platform": "Linux"}
    results.seconds = {"total": 3.0, "train": 2.0}
    return results


def _write_log(out: Path, train_hash: str, lines: list[str]) -> None:
    folder = out / "cache" / "train" / train_hash
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "metrics.jsonl").write_text("\n".join(lines) + "\n", encoding="utf-8")


def _render(out: Path, results: BenchResults, **kwargs: Any) -> tuple[str, Page]:
    write_report(results, out, **kwargs)
    text = (out / "report.html").read_text(encoding="utf-8")
    return text, parse(text)


@pytest.fixture
def report(tmp_path: Path) -> dict[str, Any]:
    results = _results()
    gallery = make_gallery()
    save_gallery(tmp_path, results.cell(M, "none", "pgd", 0.01).cell_hash, gallery)
    _write_log(tmp_path, f"t-{M}-none", [json.dumps(r) for r in LOG] + ["{not json"])
    text, page = _render(tmp_path, results)
    return {"out": tmp_path, "results": results, "text": text, "page": page, "gallery": gallery}


def test_writes_every_report_file_but_results_json(report: dict[str, Any]) -> None:
    out: Path = report["out"]
    files = {p.name for p in out.iterdir() if p.is_file()}
    assert files == set(REPORT_FILES)
    for name in ("heatmap.png", "curves.png"):
        assert decode_png_file(out / name).size[0] > 100
    assert report["text"].startswith("<!DOCTYPE html>")
    assert unbalanced(report["text"]) == []
    assert report["page"].html_attrs.get("lang") == "en"
    assert 'data-complete="true"' in report["text"]


def decode_png_file(path: Path) -> Any:
    from PIL import Image

    image = Image.open(path)
    image.load()
    assert image.format == "PNG"
    return image


def test_results_come_first_and_the_run_last(report: dict[str, Any]) -> None:
    text: str = report["text"]
    page: Page = report["page"]
    assert section_ids(page) == [
        "headline",
        "matrices",
        "scores",
        "safety",
        "gallery",
        "sanity",
        "training",
        "run",
    ]
    sentence = headline(report["results"], M)
    assert "at is the most robust defense" in sentence
    # The sentence, the robust matrix and the curves open the page, before the safety rates.
    start, end = text.index('id="headline"'), text.index('id="matrices"')
    assert start < text.index(sentence) < end
    assert start < text.index('class="matrix miou"') < end
    assert start < text.index('aria-label="mIoU against eps') < end
    assert text.index('id="training"') < text.index('id="run"') < text.index("cpu_count")


def test_every_table_is_semantic_and_nothing_is_external(report: dict[str, Any]) -> None:
    page: Page = report["page"]
    text: str = report["text"]
    assert len(page.tables) >= 8
    for table in page.tables:
        assert table["caption"], table["attrs"]
        headers = [c for row in table["rows"] for c in row if c["tag"] == "th"]
        assert headers and all(c["attrs"].get("scope") in ("col", "row") for c in headers)
    for _tag, attrs in page.tags:
        for key in ("src", "href", "srcset", "action", "data", "poster"):
            value = attrs.get(key, "")
            assert not re.match(r"^\s*(https?:)?//", value), (key, value[:60])
            if key == "href" and key in attrs:
                assert value.startswith("#"), value
    css = "".join(page.styles)
    for ref in re.findall(r"url\(([^)]*)\)", css):
        assert ref.strip("'\" ").startswith("data:"), ref
    assert "http://" not in text and "https://" not in text
    assert not [t for t, _ in page.tags if t in ("link", "iframe", "object", "embed")]
    scripts = [a for t, a in page.tags if t == "script"]
    assert len(scripts) == 1 and "src" not in scripts[0]
    assert "print-color-adjust: exact" in text and "@media print" in text


def test_matrices_print_values_mark_one_best_per_column_on_the_colormap(
    report: dict[str, Any],
) -> None:
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    page: Page = report["page"]
    results: BenchResults = report["results"]
    viridis = colormaps["viridis"]
    kinds = {"miou": ("miou", False), "obstacle_as_free": ("obstacle_as_free", True)}
    checked = 0
    for css, (metric, lower) in kinds.items():
        for table in page.tables_of(css):
            assert [name for name, _ in matrix_rows(table)] == results.defenses
            for j, eps in enumerate(results.eps):
                column = [
                    getattr(results.cell(M, d, table["attrs"]["data-attack"], eps), metric)
                    for d in results.defenses
                ]
                best = min(column) if lower else max(column)
                for (_, cells), value in zip(matrix_rows(table), column, strict=True):
                    td = cells[j]
                    assert td["text"].split()[0] == f"{value:.3f}"
                    colour = to_hex(viridis(1 - value if lower else value))
                    assert f"background-color:{colour}" in td["attrs"]["style"]
                    marked = "best" in td["attrs"]["class"].split()
                    assert marked == (value == best)
                    assert ("★" in td["text"] and "best in column" in td["text"]) == marked
                    checked += 1
    assert checked == 2 * 2 * 3
    assert len(page.tables_of("free_as_obstacle")) == 1


def test_sanity_versions_machine_and_timings(report: dict[str, Any]) -> None:
    page: Page = report["page"]
    results: BenchResults = report["results"]
    body = " ".join(page.text)
    assert "mIoU rose with eps for at" in body
    kv = {
        row[0]["text"]: row[1]["text"]
        for table in page.tables_of("kv")
        for row in table["rows"]
        if len(row) == 2
    }
    assert kv["seed"] == "7" and kv["config hash"] == "c0ffee"
    assert kv["torch"] == "2.5.1" and kv["cpu_count"] == "2"
    assert kv["total, this call (s)"] == "3.0"
    assert float(kv["all trainings, as recorded (s)"]) == sum(t.seconds for t in results.trainings)
    assert kv["defenses"] == "none\nat" or kv["defenses"] == "none at"


def test_training_curves_from_the_engine_log(report: dict[str, Any]) -> None:
    page: Page = report["page"]
    logs = page.tables_of("log")
    assert len(logs) == 1  # only none has a log
    header = [c["text"] for c in logs[0]["rows"][0]]
    assert header == ["epoch", "loss", "adv", "val mIoU", "lr", "seconds"]
    assert [c["text"] for c in logs[0]["rows"][2]] == [
        "2",
        "0.7500",
        "0.2500",
        "0.520",
        "0.005",
        "2.0",
    ]
    body = " ".join(page.text)
    assert "1 unreadable line(s) in metrics.jsonl skipped" in body
    assert "no training log (metrics.jsonl) in the cache" in body  # at
    charts = [a for t, a in page.tags if t == "figure" and "chart" in a.get("class", "")]
    # curves, heatmap, the validation mIoU of every training, the loss terms of none.
    assert len(charts) == 4 and all(a.get("role") == "img" and a["aria-label"] for a in charts)
    assert len([t for t, _ in page.tags if t == "svg"]) == 4


def test_gallery_is_drawn_from_the_saved_gallery(report: dict[str, Any]) -> None:
    page: Page = report["page"]
    data = report["gallery"]
    galleries = page.tables_of("gallery")
    assert len(galleries) == 1  # none; at has no cached gallery
    table = galleries[0]
    assert "none" in table["caption"] and "pgd" in table["caption"] and "0.01" in table["caption"]
    header = [c["text"] for c in table["rows"][0]]
    assert header[:7] == [
        "test image",
        "clean image",
        "adversarial image",
        "perturbation (amplified)",
        "ground truth",
        "clean prediction",
        "adversarial prediction",
    ]
    rows = table["rows"][1:]
    assert [row[0]["text"] for row in rows] == ["#5", "#2", "#7"]
    for k, row in enumerate(rows):
        delta, factor = amplified_perturbation(data.images[k], data.adv_images[k])
        expected = [
            image_to_uint8(data.images[k]),
            image_to_uint8(data.adv_images[k]),
            delta,
            *[mask_to_rgb(m[k], 2, 255) for m in (data.labels, data.clean_pred, data.adv_pred)],
        ]
        for td, want in zip(row[1:7], expected, strict=True):
            (img,) = td["imgs"]
            assert img["alt"]
            drawn = np.asarray(decode_png(img["src"]).convert("RGB"))
            assert np.array_equal(drawn, want)
        assert f"×{factor:.0f}" in row[3]["text"]
        assert row[7]["text"] == f"{data.clean_miou[k]:.3f}"
        assert row[8]["text"] == f"{data.adv_miou[k]:.3f}"
        assert row[9]["text"] == f"{data.clean_miou[k] - data.adv_miou[k]:+.3f}"
    # The adversarial image is shown, not only the perturbation: it differs from the clean one.
    assert rows[0][1]["imgs"][0]["src"] != rows[0][2]["imgs"][0]["src"]
    legend = [a for t, a in page.tags if t == "ul" and "legend" in a.get("class", "")]
    assert legend
    body = " ".join(page.text)
    assert "obstacle" in body and "ignored / unlabelled" in body


def test_missing_gallery_and_missing_training_get_notes(tmp_path: Path) -> None:
    results = _results()
    results.trainings = [t for t in results.trainings if t.defense != "at"]
    _, page = _render(tmp_path, results)
    body = " ".join(page.text)
    assert "no gallery is cached with this cell" in body  # none: trained, nothing cached
    assert "not trained yet (missing training)" in body  # at
    assert not page.tables_of("gallery")
    _, page = _render(tmp_path, results, gallery_size=0)
    assert "The gallery was turned off." in " ".join(page.text)


def test_gallery_size_limits_the_rows(tmp_path: Path) -> None:
    results = _results()
    save_gallery(tmp_path, results.cell(M, "at", "pgd", 0.01).cell_hash, make_gallery())
    _, page = _render(tmp_path, results, gallery_size=1)
    (table,) = page.tables_of("gallery")
    assert len(table["rows"]) == 2


def test_names_are_escaped_everywhere(tmp_path: Path) -> None:
    evil = "<script>alert(1)</script>"
    results = make_results(
        {
            (evil, "none", "pgd", 0.0): 0.8,
            (evil, "none", "pgd", 0.01): 0.5,
            (evil, 'a&"b$x$', "pgd", 0.0): 0.7,
            (evil, 'a&"b$x$', "pgd", 0.01): 0.6,
        },
        models=(component("segformer", evil),),
        defenses=(component("none"), component("at", 'a&"b$x$')),
        eps=(0.0, 0.01),
    )
    results.sanity = [SanityFinding("warning", "x", '<img src="x" onerror="alert(2)">')]
    text, page = _render(tmp_path, results)
    assert "<script>alert" not in text and "alert(1)" in text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    assert [t for t, _ in page.tags if t == "script"] == ["script"]
    assert not [a for t, a in page.tags if t == "img" and a.get("src") == "x"]
    assert "a&amp;&#34;b$x$" in text or "a&amp;&quot;b$x$" in text
    # The model name is text in the tables, the sentence and the SVG charts.
    body = " ".join(page.text)
    assert f'On {evil}, a&"b$x$ is the most robust defense' in body
    assert (
        sum(evil in c["text"] for t in page.tables_of("matrix") for c in [{"text": t["caption"]}])
        >= 1
    )


def test_partial_run_lists_missing_cells_and_trainings(tmp_path: Path) -> None:
    scores = {k: v for k, v in SCORES.items() if not (k[1] == "at" and k[3] > 0)}
    results = _results()
    results.cells = make_results(scores).cells
    results.trainings = [t for t in results.trainings if t.defense != "at"]
    results.missing = [f"{M}/at/pgd/0.01", f"{M}/at/pgd/0.03"]
    text, page = _render(tmp_path, results)
    body = " ".join(page.text)
    assert 'data-complete="false"' in text and "Partial run" in body
    assert "4 of 6 cells are finished" in body
    items = re.findall(r"<li><code>([^<]+)</code></li>", text)
    assert f"{M}/at" in items and f"{M}/at/pgd/0.01" in items and f"{M}/at/pgd/0.03" in items
    for table in page.tables_of("matrix"):
        at_row = next(cells for name, cells in matrix_rows(table) if name == "at")
        assert [c["text"] for c in at_row[1:]] == ["missing", "missing"]
        assert at_row[0]["text"] != "missing"
    assert "not trained yet" in body


def test_main_eps_and_worst_first_selection() -> None:
    from robustseg.rundir.gallery import main_eps, select_worst

    assert main_eps([0.0, 0.005, 0.02, 0.05]) == 0.005
    assert main_eps([0.0, 0.03, 0.011]) == 0.011
    assert main_eps([0.0]) is None
    eye = np.stack([np.eye(2, dtype=np.int64) * 10] * 4)  # 4 perfect images
    adv = eye.copy()
    adv[1] = [[5, 5], [0, 10]]  # drop 1 - mean(5/10, 10/15)
    adv[2] = [[0, 10], [10, 0]]  # drop 1 (worst)
    adv[3] = 0  # only ignored pixels: undefined, left out
    chosen = select_worst(eye, adv, 5)
    assert [i for i, _, _ in chosen] == [2, 1, 0]
    assert chosen[0][1:] == (1.0, 0.0)


def test_the_machines_that_computed_the_cells_are_shown_where_they_differ(tmp_path: Path) -> None:
    """A merged run names its shards' machines beside the one that assembled it."""
    results = _results()
    shard = {"cpu_model": "AMD EPYC", "cpu_family": "family 26 model 2", "cpu_count": 2,
             "torch_threads": 1, "commit": "abc1234"}  # fmt: skip
    results.computed_on = [{"machine": results.machine, "trainings": 1, "cells": 4}]
    assert "Computed on" not in _render(tmp_path / "plain", results)[0]  # nothing to add
    results.computed_on = [
        {"machine": shard, "trainings": 2, "cells": 12},
        {"machine": None, "trainings": 0, "cells": 3},
    ]
    text, page = _render(tmp_path / "merged", results)
    assert "Computed on" in text
    kv = {row[0]["text"]: row[1]["text"] for t in page.tables_of("kv") for row in t["rows"]}
    assert kv["2 trainings, 12 cells"] == (
        "AMD EPYC (family 26 model 2), 2 cores, 1 torch threads, commit abc1234"
    )
    assert kv["0 trainings, 3 cells"] == "not recorded"
