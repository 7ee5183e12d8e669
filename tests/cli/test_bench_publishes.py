"""``robustseg bench`` publishes the reports after the run: once, and again only when stale."""

from __future__ import annotations

from pathlib import Path

import pytest

from robustseg.cli.app import main
from robustseg.report import REPORT_FILES

TINY = """
image_size = 32
max_train_items = 8
max_test_items = 6
epochs = 1
eps = [0.0, 0.02]
eval_batch_size = 6
dataset_args = { num_items = 8 }
train = { batch_size = 4, lr = 0.05 }

[[models]]
name = "segformer"
args = { variant = "tiny" }

[[defenses]]
name = "none"

[[attacks]]
name = "fgsm"
"""


def _files(out: Path) -> dict[str, int]:
    """Every file of ``out`` but bench.json (which each run rewrites) by its mtime."""
    files = [p for p in out.iterdir() if p.is_file() and p.name != "bench.json"]
    return {p.name: p.stat().st_mtime_ns for p in files}


def test_bench_writes_the_reports_and_a_rerun_or_merge_keeps_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config, out = tmp_path / "bench.toml", tmp_path / "out"
    config.write_text(TINY, encoding="utf-8")
    main(["bench", str(config), "--out", str(out), "--no-progress"])
    written = _files(out)
    assert {*REPORT_FILES, "results.json", ".reports.json"} <= written.keys()
    assert "Reports in" in capsys.readouterr().out
    main(["bench", str(config), "--out", str(out), "--no-progress"])
    assert _files(out) == written  # nothing computed, nothing redrawn, results untouched
    (out / "report.html").unlink()
    main(["bench", str(config), "--out", str(out), "--merge", "--no-progress"])
    again = _files(out)
    assert (out / "report.html").stat().st_size > 0
    assert again["results.json"] == written["results.json"]
    assert again["matrix.md"] != written["matrix.md"]  # the stale reports were drawn again
