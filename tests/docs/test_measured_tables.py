"""The measured tables of docs/study-hidden.md ("Under SEA") and docs/results.md (threats)
must be what their benchmark scripts derive from the committed results files (no
hand-edited numbers), and those files must cover the protocols the docs describe."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from benchmark_scripts import load_script

ROOT = Path(__file__).resolve().parents[2]


def _block(doc: str, begin: str, end: str) -> str:
    text = (ROOT / "docs" / doc).read_text(encoding="utf-8")
    assert begin in text and end in text, f"docs/{doc} lost its generated block"
    return text.split(begin, 1)[1].split(end, 1)[0].strip()


@pytest.mark.parametrize(
    ("script", "results", "doc"),
    [
        ("study_hidden_sea", "study-hidden/sea.json", "study-hidden.md"),
        ("threats", "threats/results.json", "results.md"),
    ],
)
def test_doc_tables_are_derived_from_the_results_file(script: str, results: str, doc: str) -> None:
    module = load_script(script)
    summary = json.loads((ROOT / "docs" / results).read_text())
    assert _block(doc, module.BEGIN, module.END) == module.render_tables(summary).strip(), (
        f"docs/{doc} is stale: run .venv/bin/python benchmarks/{script}.py report"
    )


def test_sea_results_cover_the_protocol() -> None:
    study = load_script("study_hidden_sea")
    summary = json.loads((ROOT / "docs" / "study-hidden" / "sea.json").read_text())
    for setting in (
        "camvid-segformer",
        "synthetic-segformer",
        "camvid-deeplabv3",
        "finetune",
        "multiclass",
    ):
        runs = [r for r in summary["runs"] if r["setting"] == setting]
        assert {r["defense"] for r in runs} == set(study.DEFENSES), setting
        for run in runs:
            for eps in study.ROBUST_EPS:
                for attack in (study.PGD, study.SEA, study.WORST):
                    assert f"{attack}@{eps:g}" in run["miou"], (setting, run["defense"], attack)
    for setting, wanted in (
        ("camvid-segformer", {0, 1, 2}),
        ("synthetic-segformer", {0, 1, 2}),
        ("camvid-deeplabv3", {0, 1}),
    ):
        seeds = {r["seed"] for r in summary["runs"] if r["setting"] == setting}
        assert seeds == wanted, (setting, seeds)


def test_threat_results_cover_the_protocol() -> None:
    threats = load_script("threats")
    summary = json.loads((ROOT / "docs" / "threats" / "results.json").read_text())
    assert set(threats.SETTINGS) <= set(summary)  # seed 0 of each, other seeds by tag
    for setting in threats.SETTINGS:
        assert min(threats.seeds_of(summary, setting)) == 0
    assert sorted(threats.seeds_of(summary, "synthetic")) == [0, 1, 2]  # the spread measured
    for tag, data in summary.items():
        assert tag.partition("-seed")[0] in threats.SETTINGS, tag
        seed = int(tag.partition("-seed")[2] or 0)
        assert data.get("seed", 0) == seed, tag  # the file's own record matches its name
        assert set(data["models"]) == set(threats.DEFENSES), tag
        for row in data["models"].values():
            for area in threats.AREAS:
                for goal in threats.GOALS:
                    assert (
                        0 < row[f"patch@{area:g}:{goal}"]["coverage"] <= 1.25 * area
                    )  # scale <= 1.1
            assert len(row["corruptions"]) == 21
            assert all(len(s) == 5 for s in row["corruptions"].values())
    assert "transfer" in summary["camvid"]
