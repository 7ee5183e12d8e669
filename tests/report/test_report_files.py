"""Rebuilding the report from a directory (DIR or DIR/results.json), the CLI, no matplotlib."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from report_factory import make_gallery, make_results
from report_page import parse

from robustseg.errors import ConfigError
from robustseg.report import rebuild_report
from robustseg.report.html import NO_CHARTS
from robustseg.rundir.gallery import save_gallery
from robustseg.rundir.results import BenchResults

M = "segformer"
SCORES = {
    (M, "none", "pgd", 0.0): 0.8,
    (M, "none", "pgd", 0.01): 0.6,
    (M, "at", "pgd", 0.0): 0.78,
    (M, "at", "pgd", 0.01): 0.7,
}
HERE = Path(__file__).parent


def _saved(out: Path) -> BenchResults:
    results = make_results(SCORES, eps=(0.0, 0.01))
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results.to_dict()), encoding="utf-8")
    save_gallery(out, results.cell(M, "at", "pgd", 0.01).cell_hash, make_gallery(2))
    return results


@pytest.mark.parametrize("target", ["dir", "results.json"])
def test_rebuild_from_the_directory_or_its_results_json(tmp_path: Path, target: str) -> None:
    _saved(tmp_path)
    path = tmp_path if target == "dir" else tmp_path / "results.json"
    written = rebuild_report(path)
    assert {p.parent for p in written} == {tmp_path}
    assert {p.name for p in written} == {
        "report.html",
        "matrix.md",
        "matrix.csv",
        "heatmap.png",
        "curves.png",
    }
    page = parse((tmp_path / "report.html").read_text(encoding="utf-8"))
    assert len(page.tables_of("gallery")) == 1


def test_rebuild_refuses_anything_else_clearly(tmp_path: Path) -> None:
    _saved(tmp_path)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(
        ConfigError,
        match=r"Expected argument `directory` to be a bench --out "
        r"directory or its results.json, but got the file .*notes.txt",
    ):
        rebuild_report(tmp_path / "notes.txt")
    with pytest.raises(ConfigError, match=r"No bench results at .*nothing-here"):
        rebuild_report(tmp_path / "nothing-here")
    with pytest.raises(ConfigError, match="No bench results"):  # a folder, not a bench run
        rebuild_report(tmp_path / "cache")
    with pytest.raises(ConfigError, match="gallery_size"):
        rebuild_report(tmp_path, gallery_size=-1)


def test_run_stopped_before_any_result(tmp_path: Path) -> None:
    results = make_results(SCORES, eps=(0.0, 0.01))
    marker = {"config": results.config, "config_hash": results.config_hash}
    (tmp_path / "bench.json").write_text(json.dumps(marker), encoding="utf-8")
    written = rebuild_report(tmp_path)
    assert "heatmap.png" not in {p.name for p in written}
    body = " ".join(parse((tmp_path / "report.html").read_text(encoding="utf-8")).text)
    assert "Partial run" in body and "0 of 4 cells are finished" in body
    assert "No training has finished yet" in body
    assert "curves.png: no cell is finished yet" in body
    (tmp_path / "bench.json").write_text("{broken", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"Cannot read .*bench\.json"):
        rebuild_report(tmp_path)


def _cli(*args: str) -> int:
    """Run the CLI in this process; its exit status."""
    from robustseg.cli.app import main

    try:
        main(list(args))
    except SystemExit as exc:
        return 0 if exc.code is None else int(exc.code)
    return 0


def test_report_and_show_commands_take_results_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _saved(tmp_path)
    assert _cli("report", str(tmp_path / "results.json"), "--gallery", "0") == 0
    out = capsys.readouterr().out
    assert f"Wrote {tmp_path / 'report.html'}" in out and "matrix.md" in out
    assert "The gallery was turned off." in (tmp_path / "report.html").read_text()
    assert _cli("show", str(tmp_path / "results.json")) == 0
    assert "segformer / pgd: mIoU" in capsys.readouterr().out
    assert _cli("report", str(tmp_path / "matrix.md")) == 1
    err = capsys.readouterr().err
    assert err.splitlines()[0].startswith("Error: Expected argument `directory`")
    assert "Traceback" not in err


def test_report_without_matplotlib_says_so_and_keeps_tables_and_gallery(tmp_path: Path) -> None:
    _saved(tmp_path)
    script = (
        "import sys\n"
        "sys.modules['matplotlib'] = None  # import matplotlib raises ImportError\n"
        f"sys.path.insert(0, {str(HERE)!r})\n"
        "from robustseg.report import rebuild_report\n"
        f"print(sorted(p.name for p in rebuild_report({str(tmp_path)!r})))\n"
        "print('matplotlib' in sys.modules and sys.modules['matplotlib'] is not None)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.splitlines() == ["['matrix.csv', 'matrix.md', 'report.html']", "False"]
    assert "matplotlib is not installed: heatmap.png and curves.png are skipped" in done.stderr
    text = (tmp_path / "report.html").read_text(encoding="utf-8")
    page = parse(text)
    body = " ".join(page.text)
    assert NO_CHARTS in body
    assert "<svg" not in text
    cells = [c for t in page.tables_of("matrix") for row in t["rows"] for c in row]
    assert cells and not any(c["attrs"].get("style") for c in cells)  # no colour scale
    assert any("best" in c["attrs"].get("class", "").split() for c in cells)
    assert len(page.tables_of("gallery")) == 1 and len(page.imgs()) == 2 * 6
