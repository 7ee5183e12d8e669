"""benchmarks/study_hidden_recheck.py: which rows a recheck retrains, and its report's merge
(a rerun replaces only its own (dataset, model, seed) in the published recheck.json)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from benchmark_scripts import load_script

ROOT = Path(__file__).resolve().parents[2]


recheck = load_script("study_hidden_recheck", "study_hidden_recheck_under_test")


@pytest.fixture(autouse=True)
def _from_the_repository_root(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)  # the study's paths are relative to it


def test_rows_are_the_published_ones_in_table_order() -> None:
    headline = recheck.rows_to_recheck("camvid", "segformer", 0, all_rows=False)
    assert headline == ["none", "at", "mixed-at", "hidden-at", "hidden-at[detach]"]
    every = recheck.rows_to_recheck("synthetic", "segformer", 0, all_rows=True)
    assert every[:4] == ["none", "at", "mixed-at", "hidden-at"] and len(every) == 28
    # DeepLabV3 published only the baselines and the chosen setting (no centre row).
    assert recheck.rows_to_recheck("camvid", "deeplabv3", 0, all_rows=False) == [
        "none", "at", "mixed-at", "hidden-at[detach]",
    ]  # fmt: skip
    with pytest.raises(SystemExit, match="publishes no deeplabv3 rows for synthetic"):
        recheck.rows_to_recheck("synthetic", "deeplabv3", 0, all_rows=True)


def _write(root: Path, name: str, commit: str, miou: float) -> None:
    (root / name).mkdir(parents=True)
    cells = [
        {"defense": "at", "attack": "worst-case", "eps": eps, "miou": miou} for eps in (0, 0.01)
    ]
    data = {"cells": cells, "machine": {"commit": commit, "cpu_model": "AMD EPYC"}}
    (root / name / "results.json").write_text(json.dumps(data))


def test_a_rerun_replaces_only_its_own_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(recheck, "ROOT", tmp_path)
    _write(tmp_path, "camvid-deeplabv3-seed0", "abc1234", 0.5)
    committed = {
        "runs": [
            {"dataset": "camvid", "model": "deeplabv3", "seed": 0, "commit": "old", "rows": {}},
            {"dataset": "synthetic", "model": "segformer", "seed": 0, "commit": "old", "rows": {}},
        ]
    }
    merged = recheck.collect(committed)["runs"]
    assert [(r["dataset"], r["model"], r["commit"]) for r in merged] == [
        ("camvid", "deeplabv3", "abc1234"),
        ("synthetic", "segformer", "old"),
    ]
    assert merged[0]["seed"] == 0
    assert merged[0]["rows"] == {"at": {"worst-case@0": 0.5, "worst-case@0.01": 0.5}}
