"""The scores a bench run writes into results.json: the strong-evaluation scores, ``worst_of``
and SEA's dataset-level number, from the cached per-image matrices."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from bench_helpers import tiny_config

from robustseg._digest import sign
from robustseg.bench import BenchConfig, run_bench
from robustseg.bench.assemble import computed_on
from robustseg.metrics import mean_image_miou, scores_from_confusion
from robustseg.rundir.records import WORST_CASE
from robustseg.rundir.results import SCHEMA, BenchResults
from robustseg.rundir.store import BenchStore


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
    path.write_text(json.dumps(sign(record)))  # as the bench writes it (an edit is recomputed)
    merged = run_bench(config, progress=False, merge=True)
    again = merged.cell("segformer", "at", "pgd", 0.1)
    assert again is not None and again.dataset_level_miou == 0.125
    assert again.miou == cell.miou  # the per-image number is untouched
    others = [c for c in merged.cells if c.key != again.key]
    assert all(c.dataset_level_miou is None for c in others)


def test_computed_on_counts_each_machine_once_in_order_of_first_appearance() -> None:
    here, there = {"cpu_model": "A", "torch_threads": 1}, {"cpu_model": "B", "torch_threads": 2}
    units = [("trainings", here), ("cells", here), ("cells", dict(there)), ("trainings", None),
             ("cells", there), ("cells", "not a record")]  # fmt: skip
    assert computed_on(units) == [
        {"machine": here, "trainings": 1, "cells": 1},
        {"machine": there, "trainings": 0, "cells": 2},
        {"machine": None, "trainings": 1, "cells": 1},
    ]
    assert computed_on([]) == []


@pytest.mark.slow
def test_a_plain_run_was_computed_where_it_was_assembled(
    finished: tuple[BenchConfig, BenchResults],
) -> None:
    config, results = finished
    cache = config.out / "cache"
    files = [*(cache / "cells").glob("*.json"), *(cache / "train").glob("*/done.json")]
    records = [json.loads(p.read_text()) for p in files]
    assert records and all(r["machine"] == results.machine for r in records)
    cells = len(records) - len(results.trainings)
    assert results.computed_on == [{"machine": results.machine, "trainings": 2, "cells": cells}]
    assert BenchResults.load(config.out).computed_on == results.computed_on
