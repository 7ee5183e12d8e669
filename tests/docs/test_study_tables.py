"""docs/study-hidden.md's tables must be what benchmarks/study_hidden.py derives from the
committed docs/study-hidden/results.json (no hand-edited numbers), and the hidden-at
defaults must be the setting the study chose."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest
from benchmark_scripts import load_script

ROOT = Path(__file__).resolve().parents[2]


def _study() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "study_hidden", ROOT / "benchmarks" / "study_hidden.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def summary() -> dict:
    return json.loads((ROOT / "docs" / "study-hidden" / "results.json").read_text())


def test_doc_tables_are_derived_from_the_results_file(summary: dict) -> None:
    study = _study()
    text = (ROOT / "docs" / "study-hidden.md").read_text(encoding="utf-8")
    block = text.split(study.BEGIN, 1)[1].split(study.END, 1)[0]
    assert block.strip() == study.render_tables(summary).strip(), (
        "docs/study-hidden.md is stale: run .venv/bin/python benchmarks/study_hidden.py report"
    )


def test_results_file_covers_the_protocol(summary: dict) -> None:
    study = _study()
    runs = summary["runs"]
    for dataset in study.DATASETS:
        seed0 = {r["defense"] for r in runs if r["dataset"] == dataset and r["seed"] == 0}
        assert {"none", "at", "mixed-at", "hidden-at"} <= seed0
        # Every factor of the one-at-a-time sweep was trained and evaluated.
        for factor in ("layers=", "distance=", "lam=", "base=adv", "detach"):
            assert any(factor in label for label in seed0), (dataset, factor)
        for label in ("none", "at", "mixed-at"):
            seeds = {r["seed"] for r in runs if r["dataset"] == dataset and r["defense"] == label}
            assert len(seeds) >= 3, (dataset, label, seeds)
    for run in runs:
        # Strong evaluation: every attack and the worst case at every eps of the protocol.
        for eps in summary["robust_eps"]:
            for attack in ("pgd", "segpgd", "cospgd", "worst-case"):
                assert f"{attack}@{eps:g}" in run["miou"], (run["defense"], attack, eps)


def test_hidden_at_defaults_are_the_setting_the_study_chose(summary: dict) -> None:
    from robustseg import DEFENSES

    chosen = summary["chosen_default"]
    assert chosen is not None, "the study's results name no default"
    params = DEFENSES.create("hidden-at").params()
    assert params["layers"] == {chosen["args"]["layers"]: 1.0}
    assert params["distance"]["name"] == chosen["args"]["distance"]
    assert params["lam"] == chosen["args"]["lam"]
    assert params["base"] == chosen["args"]["base"]
    assert params["detach_clean"] == chosen["args"]["detach_clean"]


def test_recheck_tables_are_derived_from_the_recheck_file(summary: dict) -> None:
    recheck = load_script("study_hidden_recheck")
    measured = json.loads((ROOT / "docs" / "study-hidden" / "recheck.json").read_text())
    text = (ROOT / "docs" / "study-hidden.md").read_text(encoding="utf-8")
    assert recheck.BEGIN in text and recheck.END in text, "the recheck block is gone"
    block = text.split(recheck.BEGIN, 1)[1].split(recheck.END, 1)[0]
    assert block.strip() == recheck.render_tables(measured, summary).strip(), (
        "docs/study-hidden.md is stale: run .venv/bin/python benchmarks/study_hidden_recheck.py "
        "report"
    )
    # Every rechecked row is a published one, and every published seed-0 row was rechecked.
    published = {(r["dataset"], r["model"], r["seed"], r["defense"]) for r in summary["runs"]}
    for run in measured["runs"]:
        key = (run["dataset"], run["model"], run["seed"])
        assert {(*key, label) for label in run["rows"]} == {p for p in published if p[:3] == key}
