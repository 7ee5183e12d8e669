"""results.json schema robustseg.bench/2: the strong-evaluation scores, ``worst_of``, SEA's
dataset-level number, the diagnostics; and a robustseg.bench/1 file still loads."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from bench_helpers import tiny_config

from robustseg.bench import BenchConfig, run_bench
from robustseg.bench.results import SCHEMA, WORST_CASE, BenchResults
from robustseg.bench.store import BenchStore
from robustseg.errors import ConfigError
from robustseg.metrics import mean_image_miou, scores_from_confusion

#: A results.json written by the code before schema 2 (robustseg.bench/1), kept as it was.
V1_FILE = Path(__file__).with_name("results_schema_v1.json")

DIAGNOSTIC = {
    "model": "segformer",
    "defense": "at",
    "check": "more-iterations",
    "eps": 0.02,
    "value": 0.61,
    "reference": 0.64,
    "passed": False,
    "message": "sea with twice the iterations lowers mIoU by 0.030: the attack has not converged",
}


def test_a_schema_1_file_loads_with_defaults() -> None:
    assert json.loads(V1_FILE.read_text())["schema"] == "robustseg.bench/1"
    results = BenchResults.load(V1_FILE)
    assert len(results.cells) == 12 and results.diagnostics == []
    for cell in results.cells:
        assert math.isnan(cell.mean_class_accuracy) and math.isnan(cell.mean_image_miou)
        assert cell.dataset_level_miou is None and cell.worst_of is None
    at = results.cell("segformer", "at", "pgd", 0.02)
    assert at is not None and at.miou == pytest.approx(0.68)
    assert math.isnan(at.per_class_iou["free"]) and at.obstacle_as_free is None
    assert results.to_dict()["schema"] == SCHEMA == "robustseg.bench/3"
    assert {c.family for c in results.cells} == {"lp"}
    assert all(c.column == c.eps for c in results.cells)


def test_new_fields_round_trip_through_a_file(tmp_path: Path) -> None:
    results = BenchResults.load(V1_FILE)
    worst = results.cell("segformer", "none", WORST_CASE, 0.02)
    attacked = results.cell("segformer", "none", "pgd", 0.02)
    assert worst is not None and attacked is not None
    worst.worst_of = ["pgd", "fgsm"]
    worst.mean_class_accuracy, worst.mean_image_miou = 0.5, math.nan
    attacked.dataset_level_miou = 0.375
    results.diagnostics = [DIAGNOSTIC]
    from robustseg._atomic import atomic_write_json

    atomic_write_json(tmp_path / "results.json", results.to_dict())
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["schema"] == SCHEMA and doc["diagnostics"] == [DIAGNOSTIC]
    back = BenchResults.load(tmp_path)
    again = back.cell("segformer", "none", WORST_CASE, 0.02)
    assert again is not None and again.worst_of == ["pgd", "fgsm"]
    assert again.mean_class_accuracy == 0.5 and math.isnan(again.mean_image_miou)  # null -> NaN
    assert back.cell("segformer", "none", "pgd", 0.02).dataset_level_miou == 0.375  # type: ignore[union-attr]
    assert back.diagnostics == [DIAGNOSTIC]


def test_an_unknown_schema_names_what_it_found() -> None:
    doc = json.loads(V1_FILE.read_text())
    doc["schema"] = "robustseg.bench/9"
    with pytest.raises(
        ConfigError,
        match=r"bench/1, robustseg\.bench/2 or robustseg\.bench/3\), but got 'robustseg\.bench/9'",
    ):
        BenchResults.from_dict(doc)
    with pytest.raises(ConfigError, match="but got 'list'"):
        BenchResults.from_dict([])  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> tuple[BenchConfig, BenchResults]:
    config = tiny_config(tmp_path_factory.mktemp("schema") / "out", eps=(0.0, 0.1))
    return config, run_bench(config, progress=False)


def _matrices(config: BenchConfig, cell_hash: str) -> np.ndarray:
    return np.load(config.out / "cache" / "cells" / f"{cell_hash}.npy")


@pytest.mark.slow
def test_assemble_fills_the_scores_from_per_image_matrices(
    finished: tuple[BenchConfig, BenchResults],
) -> None:
    config, results = finished
    for cell in results.cells:
        if cell.attack == WORST_CASE:
            assert cell.worst_of == ["pgd", "fgsm"], cell.key
            continue
        assert cell.worst_of is None and cell.dataset_level_miou is None
        matrices = torch.from_numpy(_matrices(config, cell.cell_hash))
        scores = scores_from_confusion(matrices.sum(0))
        assert cell.mean_class_accuracy == pytest.approx(scores.mean_class_accuracy)
        assert cell.mean_image_miou == pytest.approx(mean_image_miou(matrices))
        assert not math.isnan(cell.mean_class_accuracy) and not math.isnan(cell.mean_image_miou)
    for defense in results.defenses:
        worst = results.cell("segformer", defense, WORST_CASE, 0.1)
        per_attack = [results.cell("segformer", defense, a, 0.1) for a in ("pgd", "fgsm")]
        assert worst is not None and all(c is not None for c in per_attack)
        # Per image the lower of the two: its mean can be no higher than either attack's.
        assert worst.mean_image_miou <= min(c.mean_image_miou for c in per_attack) + 1e-12  # type: ignore[union-attr]
    doc = json.loads((config.out / "results.json").read_text())
    assert doc["schema"] == SCHEMA and doc["diagnostics"] == []
    assert {"mean_class_accuracy", "mean_image_miou", "dataset_level_miou", "worst_of"} <= set(
        doc["cells"][0]
    )


@pytest.mark.slow
def test_a_cell_record_with_a_dataset_level_worst_case_fills_it(
    finished: tuple[BenchConfig, BenchResults],
) -> None:
    config, results = finished
    cell = results.cell("segformer", "at", "pgd", 0.1)
    assert cell is not None
    path = BenchStore(config.out).cells / f"{cell.cell_hash}.json"
    record = json.loads(path.read_text())
    record["dataset_level"] = {"miou": 0.125, "runs": ["ce", "js"], "chosen": {"ce": 4, "js": 2}}
    path.write_text(json.dumps(record))
    merged = run_bench(config, progress=False, merge=True)
    again = merged.cell("segformer", "at", "pgd", 0.1)
    assert again is not None and again.dataset_level_miou == 0.125
    assert again.miou == cell.miou  # the per-image number is untouched
    others = [c for c in merged.cells if c.key != again.key]
    assert all(c.dataset_level_miou is None for c in others)
