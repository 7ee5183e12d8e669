"""results.json: one schema, written and read back; any other schema refused in one line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from robustseg._atomic import atomic_write_json
from robustseg.errors import ConfigError
from robustseg.rundir.records import WORST_CASE, CellResult, SanityFinding, TrainingRecord
from robustseg.rundir.results import SCHEMA, BenchResults
from robustseg.rundir.store import BenchStore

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


def _cell(attack: str, eps: float, miou: float, **extra: object) -> CellResult:
    kind = "clean" if eps == 0 else ("worst-case" if attack == WORST_CASE else "attack")
    return CellResult(
        **{
            "model": "segformer",
            "defense": "none",
            "attack": attack,
            "eps": eps,
            "kind": kind,
            "miou": miou,
            "per_class_iou": {"obstacle": miou, "free": math.nan},
            "pixel_accuracy": 0.9,
            "obstacle_as_free": None,
            "free_as_obstacle": 0.1,
            "num_images": 4,
            "seconds": 1.5,
            "train_hash": "t0",
            "cell_hash": f"{attack}-{eps:g}",
            "seed": 0,
            **extra,  # type: ignore[arg-type]
        }
    )


def make_results() -> BenchResults:
    config = {
        "models": [{"name": "segformer", "label": "segformer", "args": {}}],
        "defenses": [{"name": "none", "label": "none", "args": {}}],
        "attacks": [{"name": n, "label": n, "args": {}} for n in ("pgd", "fgsm")],
        "eps": [0.0, 0.02],
    }
    cells = [
        _cell(attack, 0.0, 0.8, mean_class_accuracy=0.85, mean_image_miou=0.79)
        for attack in ("pgd", "fgsm", WORST_CASE)
    ]
    cells += [
        _cell("pgd", 0.02, 0.5, dataset_level_miou=0.375),
        _cell("fgsm", 0.02, 0.6),
        _cell(WORST_CASE, 0.02, 0.45, worst_of=["pgd", "fgsm"], mean_class_accuracy=0.5),
    ]
    return BenchResults(
        config=config,
        config_hash="c0ffee",
        cells=cells,
        trainings=[TrainingRecord("segformer", "none", "t0", 2.0, 1, 0.7, "cache/train/t0/b")],
        versions={"robustseg": "0.1.0"},
        machine={"cpu": "test"},
        seconds={"total": 3.0},
        sanity=[SanityFinding("ok", "clean-accuracy", "fine")],
        diagnostics=[DIAGNOSTIC],
        threats={"lp": ["pgd", "fgsm"]},
    )


def test_results_round_trip_through_a_file(tmp_path: Path) -> None:
    results = make_results()
    BenchStore(tmp_path).write_results(results)
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["schema"] == SCHEMA == "robustseg.bench/3" and doc["diagnostics"] == [DIAGNOSTIC]
    assert doc["cells"][0]["per_class_iou"]["free"] is None  # NaN is written as null
    back = BenchResults.load(tmp_path)
    worst = back.cell("segformer", "none", WORST_CASE, 0.02)
    assert worst is not None and worst.worst_of == ["pgd", "fgsm"]
    assert worst.mean_class_accuracy == 0.5 and math.isnan(worst.mean_image_miou)  # null -> NaN
    assert math.isnan(worst.per_class_iou["free"]) and worst.obstacle_as_free is None
    pgd = back.cell("segformer", "none", "pgd", 0.02)
    assert pgd is not None and pgd.dataset_level_miou == 0.375
    assert back.attacks == ["pgd", "fgsm", WORST_CASE] and back.diagnostics == [DIAGNOSTIC]
    assert back.trainings == results.trainings and back.sanity == results.sanity


@pytest.mark.parametrize("schema", ["robustseg.bench/1", "robustseg.bench/2", "robustseg.bench/9"])
def test_a_file_of_another_schema_is_refused_in_one_line(tmp_path: Path, schema: str) -> None:
    doc = make_results().to_dict()
    doc["schema"] = schema
    atomic_write_json(tmp_path / "results.json", doc)
    with pytest.raises(ConfigError) as caught:
        BenchResults.load(tmp_path)
    message = str(caught.value)
    assert "\n" not in message and caught.value.hint is None
    assert str(tmp_path / "results.json") in message
    assert f"schema {schema!r}" in message and f"only {SCHEMA!r}" in message
    assert "rerun `robustseg bench --out DIR`" in message and "cache is reused" in message


def test_a_document_without_a_schema_is_refused() -> None:
    with pytest.raises(ConfigError, match="schema None, but this robustseg reads only"):
        BenchResults.from_dict({"cells": []})
    with pytest.raises(ConfigError, match="schema 'list'"):
        BenchResults.from_dict([])  # type: ignore[arg-type]


def test_a_current_schema_file_missing_a_field_names_it(tmp_path: Path) -> None:
    doc = make_results().to_dict()
    del doc["threats"]
    atomic_write_json(tmp_path / "results.json", doc)
    with pytest.raises(ConfigError, match=r"results\.json is not a valid bench result: .*threats"):
        BenchResults.load(tmp_path)


def test_a_missing_or_broken_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="No bench results at"):
        BenchResults.load(tmp_path)
    (tmp_path / "results.json").write_text("{not json")
    with pytest.raises(ConfigError, match="Cannot read bench results"):
        BenchResults.load(tmp_path / "results.json")


def test_the_store_knows_when_results_json_holds_these_results(tmp_path: Path) -> None:
    store, results = BenchStore(tmp_path), make_results()
    assert not store.holds_results(results)
    store.write_results(results)
    assert store.holds_results(results)  # NaN written as null still compares equal
    results.seconds, results.machine = {"total": 99.0}, {"cpu": "other"}
    assert store.holds_results(results)  # timing and machine aside
    results.cells[0].miou = 0.1
    assert not store.holds_results(results)


@pytest.mark.parametrize("command", ["show", "report"])
def test_the_cli_refuses_an_old_results_file_with_one_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    from robustseg.cli.app import main

    doc = make_results().to_dict()
    doc["schema"] = "robustseg.bench/2"
    atomic_write_json(tmp_path / "results.json", doc)
    with pytest.raises(SystemExit) as exited:
        main([command, str(tmp_path)])
    assert exited.value.code == 1
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("Error")]
    assert len(errors) == 1 and "'robustseg.bench/2'" in errors[0]
    assert f"only {SCHEMA!r}" in errors[0] and "robustseg bench --out DIR" in errors[0]
    assert not (tmp_path / "report.html").exists()
