"""benchmarks/study_hidden_sea.py report: a partial rerun replaces only the (setting, seed)
it reran in the published results, keeps the rest, and drops the budget checks of models
that were retrained."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from benchmark_scripts import BENCHMARKS, load_script

ROOT = Path(__file__).resolve().parents[2]


sea = load_script("study_hidden_sea", "study_hidden_sea_under_test")
#: (attack, eps) of every cell a run has: clean, then PGD, SEA and the worst case per eps.
CELLS = [(sea.PGD, 0.0), *((a, e) for e in sea.ROBUST_EPS for a in (sea.PGD, sea.SEA, sea.WORST))]
LEGACY_MIOU = {f"{attack}@{eps:g}": 0.9 for attack, eps in CELLS}


def _confusions(correct: list[int]) -> np.ndarray:
    """Per-image 2-class confusion matrices: image i has ``correct[i]`` of 10 pixels right."""
    out = np.zeros((len(correct), 2, 2), dtype=np.int64)
    for i, right in enumerate(correct):
        out[i] = [
            [right // 2 + right % 2, 5 - (right // 2 + right % 2)],
            [5 - right // 2, right // 2],
        ]
    return out


def _write_run(root: Path, setting: str, seed: int, commit: str, shift: float) -> None:
    """A bench directory as the bench writes it: results.json and the cached per-image
    matrices, ``sea`` weaker than PGD on one image at eps 0.01 (per defense)."""
    run = root / f"{setting}-seed{seed}"
    (run / "cache" / "cells").mkdir(parents=True)
    cells = []
    for defense in sea.DEFENSES:
        for attack, eps in CELLS:
            name = f"{defense}-{attack}-{eps:g}"
            weaker = attack == sea.SEA and eps == 0.01
            np.save(run / "cache" / "cells" / f"{name}.npy", _confusions([8, 10 if weaker else 6]))
            cells.append({
                "defense": defense, "attack": attack, "eps": eps, "cell_hash": name,
                "miou": 0.5 + shift - eps, "seconds": 2.0,
            })  # fmt: skip
    results = {
        "config": {"seed": seed},
        "machine": {"commit": commit, "cpu_model": "AMD EPYC"},
        "trainings": [{"defense": d, "seconds": 10.0} for d in sea.DEFENSES],
        "cells": cells,
    }
    (run / "results.json").write_text(json.dumps(results))


def _legacy(settings: dict[str, list[int]]) -> dict[str, Any]:
    """A sea.json as written before per-source records (no commits, one total per setting)."""
    runs = [
        {"setting": setting, "seed": seed, "defense": defense, "miou": LEGACY_MIOU}
        for setting, seeds in settings.items()
        for seed in seeds
        for defense in sea.DEFENSES
    ]
    weaker = {s: {"images": 99, "weaker": 9, "max_excess": 0.5} for s in settings}
    budget = {"finetune/at": {"steps": 100, "eps": 0.01, "miou": 0.3}}
    return {"runs": runs, "sea_weaker_than_pgd": weaker, "budget": budget, "compute_seconds": 7.0}


@pytest.fixture
def local_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # as when run: report imports its siblings
    monkeypatch.setattr(sea, "ROOT", tmp_path / "runs")
    monkeypatch.setattr(sea, "BUDGET_FILE", tmp_path / "runs" / "budget.json")
    return tmp_path / "runs"


def test_a_partial_rerun_replaces_only_what_it_reran(local_root: Path) -> None:
    _write_run(local_root, "camvid-deeplabv3", 0, "abc1234", shift=0.1)
    committed = _legacy({"camvid-deeplabv3": [0, 1], "camvid-segformer": [0]})
    merged = sea.collect(committed)

    by_key = {(r["setting"], r["seed"], r["defense"]): r["miou"] for r in merged["runs"]}
    assert len(by_key) == 3 * len(sea.DEFENSES)  # nothing lost, nothing doubled
    assert by_key[("camvid-deeplabv3", 0, "at")]["pgd@0"] == pytest.approx(0.6)  # rerun
    assert by_key[("camvid-deeplabv3", 1, "at")] == LEGACY_MIOU  # kept
    assert by_key[("camvid-segformer", 0, "at")] == LEGACY_MIOU  # kept
    commits = {(s["setting"], s["seed"]): s["commit"] for s in merged["sources"]}
    assert commits == {
        ("camvid-deeplabv3", 0): "abc1234",
        ("camvid-deeplabv3", 1): None,
        ("camvid-segformer", 0): None,
    }
    # Counted over the rerun only (the legacy total cannot be split), and said so.
    deeplab = merged["sea_weaker_than_pgd"]["camvid-deeplabv3"]
    assert (deeplab["weaker"], deeplab["images"]) == (len(sea.DEFENSES), 6 * len(sea.DEFENSES))
    assert (deeplab["runs_counted"], deeplab["runs"]) == (1, 2)
    assert merged["sea_weaker_than_pgd"]["camvid-segformer"]["weaker"] == 9  # untouched setting
    assert merged["compute_seconds"] == pytest.approx(10.0 * 4 + 2.0 * 10 * 4)
    tables = sea.render_tables(merged)
    assert "seed 0 at `abc1234` (AMD EPYC); seed 1 from the earlier results file" in tables
    assert "(over the 1 of 2 runs that recorded it)" in tables
    assert "(3 runs of the earlier results file not timed)" not in tables  # 2 untimed
    assert "(2 runs of the earlier results file not timed)" in tables


def test_budget_checks_of_retrained_models_are_dropped(local_root: Path) -> None:
    committed = _legacy({"finetune": [0]})
    assert "finetune/at" in sea.collect(committed)["budget"]  # its models still published

    _write_run(local_root, "finetune", 0, "def5678", shift=0.0)
    assert sea.collect(committed)["budget"] == {}  # the models it attacked were replaced
    check = {"steps": 100, "eps": 0.01, "miou": 0.4, "commit": "def5678"}
    sea.BUDGET_FILE.write_text(json.dumps({"finetune/at": check}))
    assert sea.collect(committed)["budget"] == {"finetune/at": check}


def test_merging_again_changes_nothing(local_root: Path) -> None:
    _write_run(local_root, "camvid-segformer", 2, "abc1234", shift=0.05)
    once = sea.collect(_legacy({"camvid-segformer": [0, 1, 2]}))
    assert sea.collect(json.loads(json.dumps(once))) == once


def test_report_writes_the_results_and_only_the_generated_block(
    local_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sea, "DOCS", tmp_path / "docs" / "study-hidden")
    monkeypatch.chdir(tmp_path)
    doc = tmp_path / "docs" / "study-hidden.md"
    doc.parent.mkdir()
    doc.write_text(f"# Study\nhand-written\n{sea.BEGIN}\nstale table\n{sea.END}\nafter\n")
    sea.DOCS.mkdir()
    (sea.DOCS / "sea.json").write_text(json.dumps(_legacy({"camvid-segformer": [0, 1]})))
    _write_run(local_root, "camvid-segformer", 1, "abc1234", shift=0.0)

    sea.report()
    published = json.loads((sea.DOCS / "sea.json").read_text())
    sources = {(s["seed"], s["commit"]) for s in published["sources"]}
    assert sources == {(0, None), (1, "abc1234")}
    text = doc.read_text()
    assert text.startswith(f"# Study\nhand-written\n{sea.BEGIN}\n\n")
    assert text.endswith(f"\n{sea.END}\nafter\n")
    assert "stale table" not in text and sea.render_tables(published) in text

    before = (doc.read_bytes(), (sea.DOCS / "sea.json").read_bytes())
    sea.report()  # the same runs again: both files byte for byte the same
    assert (doc.read_bytes(), (sea.DOCS / "sea.json").read_bytes()) == before


def test_report_without_runs_keeps_the_published_results(
    local_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sea, "DOCS", tmp_path / "docs")
    with pytest.raises(SystemExit, match="no runs under"):
        sea.report()
    assert not (tmp_path / "docs").exists()


def test_a_doc_without_the_markers_is_left_alone(tmp_path: Path) -> None:
    blocks = load_script("_doc_blocks", "doc_blocks_under_test")
    doc = tmp_path / "page.md"
    doc.write_text("no markers here\n")
    assert not blocks.replace_block(doc, "<!-- begin -->", "<!-- end -->", "table")
    assert doc.read_text() == "no markers here\n"
