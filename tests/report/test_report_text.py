"""The report as text: best per column, matrix.md, matrix.csv, the terminal, the headline."""

from __future__ import annotations

import csv
import io
import math

from report_factory import component, make_results
from rich.console import Console

from robustseg.report import best_per_column, headline, matrix_csv, matrix_markdown, print_matrices

M = "segformer"


def _grid(**extra: float) -> dict[tuple[str, str, str, float], float]:
    scores = {
        (M, "none", "pgd", 0.0): 0.806,
        (M, "none", "pgd", 0.01): 0.726,
        (M, "none", "pgd", 0.03): 0.400,
        (M, "at", "pgd", 0.0): 0.800,
        (M, "at", "pgd", 0.01): 0.789,
        (M, "at", "pgd", 0.03): 0.700,
    }
    for key, value in extra.items():
        defense, eps = key.rsplit("_", 1)
        scores[(M, defense, "pgd", float(eps) / 100)] = value
    return scores


def test_best_per_column_marks_ties_and_skips_missing_and_undefined() -> None:
    nan = math.nan
    values = [[0.5, None, nan, 0.2], [0.7, 0.1, nan, 0.2], [0.7, None, nan, 0.1]]
    assert best_per_column(values) == [
        [False, False, False, True],
        [True, True, False, True],
        [True, False, False, False],
    ]
    assert best_per_column(values, lower_is_better=True) == [
        [True, False, False, False],
        [False, True, False, False],
        [False, False, False, True],
    ]
    assert best_per_column([]) == []


def test_markdown_bolds_one_best_per_column_in_every_table() -> None:
    text = matrix_markdown(make_results(_grid()))
    assert "| none | **0.806** | 0.726 | 0.400 |" in text
    assert "| at | 0.800 | **0.789** | **0.700** |" in text
    # The safety rate: the lowest is the best.
    assert "| none | **0.194** | 0.274 | 0.600 |" in text
    assert "| at | 0.200 | **0.211** | **0.300** |" in text
    assert headline(make_results(_grid()), M) in text
    assert text.index("## Sanity checks") > text.index("obstacle predicted free")


def test_markdown_partial_and_csv() -> None:
    scores = _grid()
    del scores[(M, "at", "pgd", 0.03)]
    results = make_results(scores)
    results.missing = ["segformer/at/pgd/0.03"]
    text = matrix_markdown(results)
    assert "**Partial run**: 1 cells missing." in text
    assert "| at | 0.800 | **0.789** | - |" in text
    rows = list(csv.reader(io.StringIO(matrix_csv(results))))
    assert rows[0] == ["model", "attack", "defense", "eps=0", "eps=0.01", "eps=0.03"]
    assert rows[1] == [M, "pgd", "none", "0.806000", "0.726000", "0.400000"]
    assert rows[2] == [M, "pgd", "at", "0.800000", "0.789000", ""]


def test_terminal_marks_the_same_best_cells() -> None:
    console = Console(record=True, width=120, force_terminal=True, color_system="truecolor")
    print_matrices(make_results(_grid()), console)
    printed = console.export_text(styles=True, clear=False)
    plain = console.export_text()
    assert "segformer / pgd: mIoU" in plain
    lines = printed.splitlines()
    none_row = next(line for line in lines if "none" in line)
    at_row = next(line for line in lines if "at " in line and "none" not in line)
    assert "\x1b[32m0.806" in none_row and "\x1b[32m0.726" not in none_row
    assert "\x1b[32m0.789" in at_row and "\x1b[32m0.700" in at_row
    assert "\x1b[32m0.800" not in at_row


def test_headline_names_the_most_robust_defense_and_its_clean_cost() -> None:
    assert headline(make_results(_grid()), M) == (
        "On segformer, at is the most robust defense: it keeps 0.789 mIoU at eps 0.01 under "
        "pgd (none: 0.726), for 0.006 clean mIoU (0.800 clean, none: 0.806)."
    )
    gains = make_results(_grid(at_0=0.810))
    assert headline(gains, M).endswith("with no loss of clean mIoU (0.810 clean, none: 0.806).")
    undefended = make_results(_grid(none_1=0.9))
    assert headline(undefended, M) == (
        "On segformer, the undefended none is the most robust: 0.900 mIoU at eps 0.01 under "
        "pgd; no defense of the grid beats it."
    )


def test_headline_uses_the_worst_case_row_and_the_main_eps() -> None:
    attacks = (component("pgd"), component("fgsm"))
    scores = {
        (M, "none", "pgd", 0.0): 0.8,
        (M, "at", "pgd", 0.0): 0.75,
        (M, "none", "worst-case", 0.005): 0.5,
        (M, "at", "worst-case", 0.005): 0.6,
        (M, "none", "worst-case", 0.05): 0.1,
        (M, "at", "worst-case", 0.05): 0.3,
        # Only the per-attack rows prefer none: the worst case decides.
        (M, "none", "pgd", 0.005): 0.9,
        (M, "at", "pgd", 0.005): 0.6,
    }
    results = make_results(scores, attacks=attacks, eps=(0.0, 0.005, 0.05))
    assert headline(results, M) == (
        "On segformer, at is the most robust defense: it keeps 0.600 mIoU at eps 0.005 under "
        "the worst case of pgd, fgsm (none: 0.500), for 0.050 clean mIoU (0.750 clean, "
        "none: 0.800)."
    )


def test_headline_without_baseline_or_attacked_cells() -> None:
    defenses = (component("at"), component("hidden-at", "hat"))
    scores = {(M, "at", "pgd", 0.0): 0.7, (M, "at", "pgd", 0.01): 0.5, (M, "hat", "pgd", 0.01): 0.6}
    results = make_results(scores, defenses=defenses)
    assert headline(results, M) == (
        "On segformer, hat is the most robust defense: it keeps 0.600 mIoU at eps 0.01 under "
        "pgd, its clean mIoU is not evaluated yet."
    )
    del results.cells[-1]  # hat at 0.01
    assert "(no undefended `none` row to compare with)" in headline(results, M)
    clean_only = make_results({(M, "none", "pgd", 0.0): 0.8}, eps=(0.0,))
    assert headline(clean_only, M) == "On segformer, no attacked cell is in this grid (no eps > 0)."
    unfinished = make_results({(M, "none", "pgd", 0.0): 0.8})
    assert headline(unfinished, M) == ("On segformer, no cell under pgd at eps 0.01 is finished.")


def test_docstring_examples_of_the_report_run() -> None:
    import doctest

    import robustseg.report.best

    result = doctest.testmod(robustseg.report.best, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
