"""The report of a real (tiny) bench run: numbers, training logs and the cached gallery."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from report_page import decode_png, matrix_rows, parse

from robustseg.bench import BenchConfig, ComponentSpec, quick_config
from robustseg.report import REPORT_FILES, write_report
from robustseg.rundir.gallery import load_gallery, select_worst
from robustseg.rundir.results import BenchResults
from robustseg.visualize import class_palette

pytestmark = pytest.mark.slow  # one real bench run per session (training and attacks)


def tiny_config(out: Path) -> BenchConfig:
    """The smallest real bench: 2 defenses, 2 attacks (so worst-case rows exist), 2 eps."""
    return replace(
        quick_config(BenchConfig(out=out)),
        image_size=32,
        max_train_items=16,
        max_test_items=8,
        val_split="",
        epochs=1,
        eps=(0.0, 0.01),
        defenses=(ComponentSpec("none"), ComponentSpec("at", {"attack": "fgsm"})),
        attacks=(ComponentSpec("pgd", {"steps": 2}), ComponentSpec("fgsm")),
        train={"batch_size": 8},
        eval_batch_size=8,
        device="cpu",
    )


def bench_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished tiny bench run with its report; a second caller reuses its cache."""
    from robustseg.bench import run_bench

    out = tmp_path_factory.getbasetemp() / "report-bench"
    results = run_bench(tiny_config(out), progress=False)
    write_report(results, out)
    return out


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = bench_dir(tmp_path_factory)
    text = (out / "report.html").read_text(encoding="utf-8")
    return {"out": out, "text": text, "page": parse(text), "results": BenchResults.load(out)}


def _labels(rgb: np.ndarray, palette: np.ndarray) -> np.ndarray:
    return np.argmin(np.abs(rgb[:, :, None, :].astype(int) - palette[None, None]).sum(-1), axis=-1)


def _confusion(labels: np.ndarray, pred: np.ndarray, num_classes: int) -> np.ndarray:
    valid = (labels >= 0) & (labels < num_classes)
    flat = labels[valid] * num_classes + pred[valid]
    return np.bincount(flat, minlength=num_classes**2).reshape(num_classes, num_classes)


def test_every_report_file_and_the_matrices_of_the_run(run: dict[str, Any]) -> None:
    out: Path = run["out"]
    results: BenchResults = run["results"]
    assert results.complete
    assert all((out / name).is_file() for name in REPORT_FILES)
    page = run["page"]
    tables = page.tables_of("robust") + page.tables_of("miou")
    assert [t["attrs"]["data-attack"] for t in tables] == ["worst-case", "pgd", "fgsm"]
    assert "robust" in tables[0]["attrs"]["class"]
    for table in tables:
        for defense, cells in matrix_rows(table):
            for eps, td in zip(results.eps, cells, strict=True):
                cell = results.cell(results.models[0], defense, table["attrs"]["data-attack"], eps)
                assert td["text"].split()[0] == f"{cell.miou:.3f}"
    metrics = ("obstacle_as_free", "pixel_accuracy", "mean_class_accuracy", "mean_image_miou")
    for metric in metrics:
        assert page.tables_of(metric), metric
        for table in page.tables_of(metric):
            for defense, cells in matrix_rows(table):
                for eps, td in zip(results.eps, cells, strict=True):
                    attack = table["attrs"]["data-attack"]
                    cell = results.cell(results.models[0], defense, attack, eps)
                    assert td["text"].split()[0] == f"{getattr(cell, metric):.3f}"
    kv = {
        r[0]["text"]: r[1]["text"] for t in page.tables_of("kv") for r in t["rows"] if len(r) == 2
    }
    assert kv["seed"] == str(results.config["seed"]) and kv["config hash"] == results.config_hash
    assert kv["cpu_count"] == str(results.machine["cpu_count"])
    assert kv["torch"] == results.versions["torch"]


def test_training_curves_from_the_engine_log(run: dict[str, Any]) -> None:
    results: BenchResults = run["results"]
    logs = run["page"].tables_of("log")
    assert len(logs) == len(results.trainings)
    for table, training in zip(logs, results.trainings, strict=True):
        lines = (run["out"] / "cache" / "train" / training.train_hash / "metrics.jsonl").read_text()
        records = [json.loads(line) for line in lines.splitlines() if line.strip()]
        header = [c["text"] for c in table["rows"][0]]
        assert len(table["rows"]) - 1 == len(records)
        for term, value in records[-1]["train"].items():
            assert table["rows"][-1][header.index(term)]["text"] == f"{value:.4f}"


def test_gallery_shows_the_cached_worst_hit_images_of_the_evaluation(run: dict[str, Any]) -> None:
    out: Path = run["out"]
    results: BenchResults = run["results"]
    model = results.models[0]
    num_classes = len(results.cells[0].per_class_iou)
    palette = np.array(class_palette(num_classes, 1))
    galleries = run["page"].tables_of("gallery")
    assert len(galleries) == len(results.defenses)
    for table, defense in zip(galleries, results.defenses, strict=True):
        clean = results.cell(model, defense, "pgd", 0.0)
        adv = results.cell(model, defense, "pgd", 0.01)
        clean_cm = np.load(out / "cache" / "cells" / f"{clean.cell_hash}.npy")
        adv_cm = np.load(out / "cache" / "cells" / f"{adv.cell_hash}.npy")
        data = load_gallery(out, adv.cell_hash)
        assert data is not None
        chosen = select_worst(clean_cm, adv_cm, len(data))
        rows = table["rows"][1:]
        assert [int(r[0]["text"].lstrip("#")) for r in rows] == [i for i, _, _ in chosen]
        for row, (index, clean_miou, adv_miou) in zip(rows, chosen, strict=True):
            assert row[7]["text"] == f"{clean_miou:.3f}" and row[8]["text"] == f"{adv_miou:.3f}"
            truth = _labels(
                np.asarray(decode_png(row[4]["imgs"][0]["src"]).convert("RGB")), palette
            )
            k = int(np.flatnonzero(data.indices == index)[0])
            valid = data.labels[k] < num_classes
            assert np.array_equal(truth[valid], data.labels[k][valid])
            # Decoded back into labels, both predictions give the evaluated confusion matrices.
            for td, matrices in ((row[5], clean_cm), (row[6], adv_cm)):
                pred = _labels(np.asarray(decode_png(td["imgs"][0]["src"]).convert("RGB")), palette)
                assert np.array_equal(
                    _confusion(data.labels[k], pred, num_classes), matrices[index]
                )
            clean_img = np.asarray(decode_png(row[1]["imgs"][0]["src"]), dtype=int)
            adv_img = np.asarray(decode_png(row[2]["imgs"][0]["src"]), dtype=int)
            assert 0 < np.abs(clean_img - adv_img).max() <= round(0.01 * 255) + 1
