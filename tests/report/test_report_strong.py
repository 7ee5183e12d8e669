"""The report of a strong evaluation: aAcc / mAcc / mean per-image mIoU beside mIoU, the robust
row named by the attacks it is the worst case of, SEA's dataset-level worst case, and the
gradient-masking diagnostics, in matrix.md, report.html, the terminal and ``robustseg show``."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from report_factory import component, make_diagnostic, make_results, scores_of
from report_page import matrix_rows, parse, section_ids
from rich.console import Console

from robustseg.cli import main
from robustseg.report import matrix_markdown, print_matrices, write_report
from robustseg.rundir.records import WORST_CASE, SanityFinding
from robustseg.rundir.results import BenchResults

M = "segformer"
ATTACKS = ("pgd", "segpgd", "cospgd", "sea")
ROBUST = "robust mIoU = worst case of pgd, segpgd, cospgd, sea"
#: mIoU at eps 0.01 of (defense, attack); the clean scores are 0.81 (none) and 0.78 (at).
ATTACKED = {
    ("none", "pgd"): 0.52,
    ("none", "segpgd"): 0.5,
    ("none", "cospgd"): 0.51,
    ("none", "sea"): 0.44,
    ("none", WORST_CASE): 0.43,
    ("at", "pgd"): 0.7,
    ("at", "segpgd"): 0.69,
    ("at", "cospgd"): 0.7,
    ("at", "sea"): 0.66,
    ("at", WORST_CASE): 0.65,
}
DATASET_LEVEL = {"none": 0.402, "at": 0.637}


def strong_results(*, diagnostics: bool = True, dataset_level: bool = True) -> BenchResults:
    scores = {(M, "none", "pgd", 0.0): 0.81, (M, "at", "pgd", 0.0): 0.78}
    scores.update({(M, d, a, 0.01): v for (d, a), v in ATTACKED.items()})
    results = make_results(scores, attacks=[component(a) for a in ATTACKS], eps=(0.0, 0.01))
    if dataset_level:
        for defense, value in DATASET_LEVEL.items():
            results.cell(M, defense, "sea", 0.01).dataset_level_miou = value  # type: ignore[union-attr]
    results.sanity = [SanityFinding("ok", "all", "mIoU does not rise with eps")]
    if diagnostics:
        failed, passed = make_diagnostic(), make_diagnostic(True, check="large-eps", eps=0.25)
        passed.update(value=0.01, reference=0.05, message="eps 0.25 drives mIoU to the floor")
        results.diagnostics = [failed, passed]
        results.sanity.append(SanityFinding("warning", "gradient-masking", failed["message"]))
    return results


def _lines_of(text: str, heading: str) -> list[str]:
    """The table rows under a Markdown heading."""
    block = text.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    return [line for line in block.splitlines() if line.startswith("| ")]


def test_markdown_shows_the_scores_beside_miou_and_labels_the_robust_row() -> None:
    text = matrix_markdown(strong_results())
    assert _lines_of(text, f"{M} / worst-case: {ROBUST}")[1:] == [
        "| none | **0.810** | 0.430 |",
        "| at | 0.780 | **0.650** |",
    ]
    rows = _lines_of(
        text,
        f"{M}, clean and at eps 0.01: mIoU, aAcc, mAcc, mean per-image mIoU, dataset-level mIoU",
    )
    assert (
        rows[0]
        == "| row | defense | mIoU | aAcc | mAcc | mean per-image mIoU | dataset-level mIoU |"
    )
    assert rows[1:3] == [
        "| clean | none | 0.810 | 0.810 | 0.799 | 0.788 | - |",
        "| clean | at | 0.780 | 0.780 | 0.769 | 0.758 | - |",
    ]
    expected = []
    for attack in (*ATTACKS, WORST_CASE):
        for defense in ("none", "at"):
            miou = ATTACKED[(defense, attack)]
            level = DATASET_LEVEL.get(defense) if attack == "sea" else None
            values = [miou, *scores_of(miou).values(), level]
            texts = ["-" if v is None else f"{v:.3f}" for v in values]
            expected.append(f"| {attack} | {defense} | " + " | ".join(texts) + " |")
    assert rows[3:] == expected
    # SEA's dataset-level worst case: next to its own rows, the clean column is clean mIoU.
    assert _lines_of(
        text, f"{M} / sea: dataset-level worst case mIoU (greedy over the attack's runs)"
    )[1:] == ["| none | **0.810** | 0.402 |", "| at | 0.780 | **0.637** |"]
    assert text.count("dataset-level worst case mIoU") == 1  # only sea recorded one
    assert "under the worst case of pgd, segpgd, cospgd, sea" in text  # the headline


def test_markdown_flags_a_failed_diagnostic_in_bold() -> None:
    text = matrix_markdown(strong_results())
    failed = make_diagnostic()
    sentence = f"{M}/at failed the more-iterations check at eps 0.01: {failed['message']}"
    assert f"\n**Warning: {sentence}**\n" in text
    assert text.index(sentence) < text.index(f"## {M} / pgd: mIoU")  # by the headline
    assert f"- **warning: {failed['message']}**" in text  # the sanity line
    rows = _lines_of(text, "Gradient-masking diagnostics")
    assert rows[0] == "| model | defense | check | eps | mIoU | reference mIoU | result | message |"
    row = (
        f"| {M} | at | more-iterations | 0.01 | 0.741 | 0.789 | **FAILED** | {failed['message']} |"
    )
    assert rows[1] == row
    assert rows[2].startswith(f"| {M} | at | large-eps | 0.25 | 0.010 | 0.050 | passed |")
    quiet = matrix_markdown(strong_results(diagnostics=False))
    assert "Warning" not in quiet and "**warning" not in quiet and "diagnostics" not in quiet


def _terminal(results: BenchResults) -> tuple[str, str]:
    console = Console(record=True, width=200, force_terminal=True, color_system="truecolor")
    print_matrices(results, console)
    return console.export_text(styles=True, clear=False), console.export_text()


def test_terminal_prints_the_scores_table_the_robust_label_and_a_red_warning() -> None:
    styled, plain = _terminal(strong_results())
    assert f"{M} / worst-case: {ROBUST}" in plain
    assert f"{M} / sea: dataset-level worst case mIoU (greedy over its runs)" in plain
    title = f"{M}, clean and at eps 0.01: mIoU, aAcc, mAcc, mean per-image mIoU, dataset-level mIoU"
    assert title in plain
    lines = plain.splitlines()
    robust_at = next(
        line for line in lines if line.split()[:5] == ["│", WORST_CASE, "│", "at", "│"]
    )
    assert re.findall(r"\d\.\d{3}|-", robust_at.split(" at ", 1)[1]) == [
        "0.650",
        "0.650",
        "0.639",
        "0.628",
        "-",
    ]
    sea_none = next(
        line for line in lines if line.split()[:3] == ["│", "sea", "│"] and "none" in line
    )
    assert sea_none.split()[-2] == "0.402"
    clean_at = next(line for line in lines if line.split()[:4] == ["│", "clean", "│", "at"])
    assert "0.780" in clean_at and "0.769" in clean_at and "0.758" in clean_at
    failed = make_diagnostic()["message"]
    warning = next(line for line in styled.splitlines() if "warning: segformer/at failed" in line)
    assert warning.startswith("\x1b[1;31mwarning: ")  # bold red
    assert f"warning: {M}/at failed the more-iterations check at eps 0.01: {failed}" in plain
    assert "FAILED" in plain and "passed" in plain
    assert plain.count(failed) == 1  # the sanity warning repeating it is that red line


def test_terminal_without_new_scores_or_diagnostics() -> None:
    _, plain = _terminal(strong_results(diagnostics=False, dataset_level=False))
    assert "dataset-level" not in plain and "diagnostics" not in plain and "FAILED" not in plain
    assert f"{M}, clean and at eps 0.01: mIoU, aAcc, mAcc, mean per-image mIoU\n" in plain


def test_html_has_the_scores_section_the_dataset_level_table_and_warning_boxes(
    tmp_path: Path,
) -> None:
    results = strong_results()
    write_report(results, tmp_path, gallery_size=0)
    text = (tmp_path / "report.html").read_text(encoding="utf-8")
    page = parse(text)
    assert "scores" in section_ids(page)
    (robust,) = page.tables_of("robust")
    assert robust["caption"].startswith(f"{M}: {ROBUST} (per image)")
    (level,) = page.tables_of("dataset_level_miou")
    assert level["attrs"]["data-attack"] == "sea"
    assert [[c["text"].split()[0] for c in cells] for _, cells in matrix_rows(level)] == [
        ["0.810", "0.402"],
        ["0.780", "0.637"],
    ]
    head = text[text.index('id="headline"') : text.index('id="matrices"')]
    assert head.index('class="matrix robust"') < head.index('class="matrix dataset_level_miou"')
    for metric in ("pixel_accuracy", "mean_class_accuracy", "mean_image_miou"):
        tables = page.tables_of(metric)
        assert len(tables) == len(ATTACKS) + 1, metric
        sea = next(t for t in tables if t["attrs"]["data-attack"] == "sea")
        at_row = dict(matrix_rows(sea))["at"]
        assert at_row[1]["text"].split()[0] == f"{getattr_score(metric, 0.66):.3f}"
    scores = text[text.index('id="scores"') : text.index('id="safety"')]
    assert "mean over test images" in scores
    # A failed diagnostic: a warning box by the headline and in the sanity checks.
    boxes = re.findall(r'<div class="warning-box" role="alert">(.*?)</div>', text, re.S)
    assert len(boxes) == 2
    assert "failed the more-iterations check" in boxes[0]
    assert "1 check(s) failed" in boxes[1] and make_diagnostic()["message"] in boxes[1]
    (table,) = page.tables_of("diagnostics")
    assert [c["text"] for c in table["rows"][0]][-2:] == ["result", "message"]
    failed_rows = re.findall(r'<tr class="failed">.*?</tr>', text)
    assert len(failed_rows) == 1 and "FAILED" in failed_rows[0]


def getattr_score(metric: str, miou: float) -> float:
    return scores_of(miou)[metric]


def test_html_without_diagnostics_has_no_warning_box(tmp_path: Path) -> None:
    write_report(strong_results(diagnostics=False, dataset_level=False), tmp_path, gallery_size=0)
    text = (tmp_path / "report.html").read_text(encoding="utf-8")
    page = parse(text)
    assert "warning-box" not in text.split("</style>", 1)[1]
    assert not page.tables_of("diagnostics") and not page.tables_of("dataset_level_miou")


def test_show_prints_the_scores_and_the_failed_check(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    results = strong_results()
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(results.to_dict()))
    main(["show", str(tmp_path / "a")])
    out = " ".join(capsys.readouterr().out.split())
    assert ROBUST in out and "mAcc" in out and "mean per-image mIoU" in out
    assert "failed the more-iterations check" in out
    main(["show", str(tmp_path / "a"), str(tmp_path / "b")])
    out = " ".join(capsys.readouterr().out.split())  # rich wraps long lines
    assert ROBUST in out and "(diff)" in out
    assert out.count(make_diagnostic()["message"]) == 2  # once per directory


def test_a_message_that_names_its_model_is_not_prefixed_again() -> None:
    from robustseg.report.masking_panel import failed_diagnostics, warning_messages

    results = strong_results(diagnostics=False)
    message = f"{M}/at at eps 0.01: sea x2 leaves mIoU 0.60 against 0.65; not converged"
    results.diagnostics = [make_diagnostic(message=message), make_diagnostic(True)]
    assert failed_diagnostics(results) == [f"more-iterations check failed: {message}"]
    assert warning_messages(results) == [f"more-iterations check failed: {message}"]
    results.sanity.append(SanityFinding("warning", "gradient-masking", message))
    assert warning_messages(results) == [message]  # the sanity warning already says it


def test_the_headline_warns_when_the_most_robust_defense_failed_a_check() -> None:
    from robustseg.report import headline

    results = strong_results()
    assert headline(results, M).endswith(
        "(0.780 clean, none: 0.810). Warning: at failed the more-iterations gradient-masking "
        "check, so this number may overstate its robustness."
    )
    results.diagnostics.append(make_diagnostic(check="transfer"))
    assert "at failed the more-iterations, transfer gradient-masking checks," in headline(
        results, M
    )
    results.diagnostics = [make_diagnostic(defense="none"), make_diagnostic(True)]
    assert "Warning" not in headline(results, M)  # none failed, but at is the most robust
