"""The bench runner on real (tiny) models and data: cache, resume, reports, guards."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from bench_helpers import tiny_config
from cli_exit import cli_exit_code as exit_code
from rich.console import Console

from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.cli import main
from robustseg.errors import ConfigError, UnknownNameError
from robustseg.metrics import per_image_confusion
from robustseg.report import publish_report
from robustseg.rundir import RunDir
from robustseg.rundir.gallery import GALLERY_SIZE, load_gallery, select_worst
from robustseg.rundir.records import WORST_CASE
from robustseg.rundir.results import SCHEMA, BenchResults


def snapshot(out: Path) -> dict[str, int]:
    return {
        str(p.relative_to(out)): p.stat().st_mtime_ns
        for p in (out / "cache").rglob("*")
        if p.is_file()
    }


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> tuple[BenchConfig, BenchResults]:
    config = tiny_config(tmp_path_factory.mktemp("bench") / "out")
    results = run_bench(config, progress=False)
    publish_report(results, config.out)  # what `robustseg bench` does after the run
    return config, results


def test_complete_grid_and_reports(finished: tuple[BenchConfig, BenchResults]) -> None:
    config, results = finished
    assert results.complete and results.missing == []
    assert results.attacks == ["pgd", "fgsm", WORST_CASE]
    # one record per (defense, attack incl. worst-case, eps)
    assert len(results.cells) == 2 * 3 * 3
    for name in (
        "results.json",
        "matrix.csv",
        "matrix.md",
        "heatmap.png",
        "curves.png",
        "bench.json",
    ):
        assert (config.out / name).stat().st_size > 0, name
    doc = json.loads((config.out / "results.json").read_text())
    assert doc["schema"] == SCHEMA
    cell = doc["cells"][0]
    for key in (
        "model",
        "defense",
        "attack",
        "eps",
        "miou",
        "per_class_iou",
        "obstacle_as_free",
        "free_as_obstacle",
        "train_hash",
        "cell_hash",
        "seed",
        "seconds",
    ):
        assert key in cell
    assert doc["versions"]["torch"]
    rows, eps, values = results.matrix("segformer", "pgd")
    assert rows == ["none", "at"] and eps == [0.0, 0.02, 0.1]
    assert all(0.0 <= v <= 1.0 for row in values for v in row if v is not None)
    csv_lines = (config.out / "matrix.csv").read_text().splitlines()
    assert csv_lines[0] == "model,attack,defense,eps=0,eps=0.02,eps=0.1"
    assert len(csv_lines) == 1 + 2 * 3
    md = (config.out / "matrix.md").read_text()
    assert "## segformer / pgd: mIoU" in md and "| defense | clean | 0.02 | 0.1 |" in md
    assert "## Sanity checks" in md


def test_clean_column_shared_and_worst_case_is_worst(
    finished: tuple[BenchConfig, BenchResults],
) -> None:
    _, results = finished
    for defense in ("none", "at"):
        clean = {a: results.cell("segformer", defense, a, 0.0).miou for a in results.attacks}  # type: ignore[union-attr]
        assert len(set(clean.values())) == 1
        for eps in (0.02, 0.1):
            worst = results.cell("segformer", defense, WORST_CASE, eps)
            single = [results.cell("segformer", defense, a, eps) for a in ("pgd", "fgsm")]
            assert worst is not None and all(s is not None for s in single)
            # Per image the worst attack is chosen, so the pooled mIoU can not beat the best attack
            # by much; it is at most the smaller of the two single-attack scores plus pooling slack.
            assert worst.miou <= min(s.miou for s in single) + 0.02  # type: ignore[union-attr]


def test_rerun_redoes_nothing_and_gives_the_same_results(
    finished: tuple[BenchConfig, BenchResults],
) -> None:
    config, results = finished
    before = snapshot(config.out)
    again = run_bench(config, progress=False)
    assert snapshot(config.out) == before
    assert [c.miou for c in again.cells] == [c.miou for c in results.cells]


def test_a_copied_directory_rerun_from_elsewhere_reuses_everything(
    finished: tuple[BenchConfig, BenchResults], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config, results = finished
    copy = tmp_path / "moved" / "r"
    shutil.copytree(config.out, copy)
    before = snapshot(copy)
    for path in (copy / "cache").rglob("*.json"):  # no record names where it was written
        assert str(config.out) not in path.read_text(), path
    monkeypatch.chdir(copy.parent)
    printed = io.StringIO()
    again = run_bench(replace(config, out=Path("r")), progress=False, console=Console(file=printed))
    assert snapshot(copy) == before
    assert "all 2 trainings and 10 cells reused from the cache" in printed.getvalue()
    assert [c.miou for c in again.cells] == [c.miou for c in results.cells]


def test_the_gallery_is_cached_with_its_cell(finished: tuple[BenchConfig, BenchResults]) -> None:
    config, results = finished
    from robustseg.engine import load_model

    for training in results.trainings:
        clean = results.cell(training.model, training.defense, "pgd", 0.0)
        cell = results.cell(training.model, training.defense, "pgd", 0.02)  # main eps
        assert clean is not None and cell is not None
        gallery = load_gallery(config.out, cell.cell_hash)
        assert gallery is not None and gallery.attack == "pgd" and gallery.eps == 0.02
        assert 0 < len(gallery) <= GALLERY_SIZE
        # The worst-hit images, chosen from the cached per-image matrices.
        cached = [
            np.load(config.out / "cache" / "cells" / f"{c.cell_hash}.npy") for c in (clean, cell)
        ]
        assert gallery.indices.tolist() == [i for i, _, _ in select_worst(*cached, GALLERY_SIZE)]
        # The stored adversarial images are the evaluated ones: the checkpoint predicts on
        # them exactly the cached per-image confusion.
        model, _ = load_model(config.out / training.checkpoint)
        with torch.no_grad():
            pred = model(torch.from_numpy(gallery.adv_images)).argmax(1)
        again = per_image_confusion(pred, torch.from_numpy(gallery.labels), 2, 255).numpy()
        np.testing.assert_array_equal(again, cached[1][gallery.indices])
        np.testing.assert_array_equal(pred.numpy(), gallery.adv_pred)
        assert np.abs(gallery.adv_images - gallery.images).max() <= 0.02 + 1e-6
    # Only the first attack's main-eps cell carries a gallery.
    others = [c for c in results.cells if c.attack != "pgd" or c.eps != 0.02]
    assert not any(RunDir(config.out).gallery(c.cell_hash).exists() for c in others)


def test_a_cached_cell_without_its_gallery_gets_one_and_nothing_else_changes(
    finished: tuple[BenchConfig, BenchResults],
) -> None:
    config, results = finished
    cell = results.cell("segformer", "at", "pgd", 0.02)
    assert cell is not None
    path = RunDir(config.out).gallery(cell.cell_hash)
    stored = load_gallery(config.out, cell.cell_hash)
    path.unlink()
    before = snapshot(config.out)
    run_bench(config, progress=False)
    after = snapshot(config.out)
    assert {k for k in after if after[k] != before.get(k)} == {str(path.relative_to(config.out))}
    again = load_gallery(config.out, cell.cell_hash)
    assert stored is not None and again is not None
    np.testing.assert_array_equal(again.adv_images, stored.adv_images)


def test_a_noop_rerun_rewrites_no_report_until_one_is_missing(
    finished: tuple[BenchConfig, BenchResults],
) -> None:
    config, _ = finished
    publish_report(run_bench(config, progress=False), config.out)

    def reports() -> dict[str, int]:
        return {
            p.name: p.stat().st_mtime_ns
            for p in config.out.iterdir()
            if p.is_file() and p.name != "bench.json"
        }

    before = reports()
    assert {"results.json", "report.html", "matrix.md", ".reports.json"} <= before.keys()
    assert publish_report(run_bench(config, progress=False), config.out) == []
    assert reports() == before
    (config.out / "report.html").unlink()
    assert publish_report(run_bench(config, progress=False), config.out)
    assert (config.out / "report.html").stat().st_size > 0
    assert reports()["results.json"] == before["results.json"]  # the results did not change


def test_a_run_that_changed_the_cache_draws_the_reports_again(
    finished: tuple[BenchConfig, BenchResults],
) -> None:
    config, results = finished
    publish_report(run_bench(config, progress=False), config.out)
    cell = results.cell("segformer", "at", "pgd", 0.1)
    assert cell is not None and RunDir(config.out).reports_stamp.is_file()
    RunDir(config.out).gallery(cell.cell_hash).unlink(missing_ok=True)
    RunDir(config.out).cell_json(cell.cell_hash).unlink()
    again = run_bench(config, progress=False)  # recomputes the cell: the stamp is dropped
    assert not RunDir(config.out).reports_stamp.exists()
    assert publish_report(again, config.out) and RunDir(config.out).reports_stamp.is_file()


def test_missing_cell_is_recomputed_identically(
    finished: tuple[BenchConfig, BenchResults], tmp_path: Path
) -> None:
    config, results = finished
    target = results.cell("segformer", "at", "pgd", 0.1)
    assert target is not None
    (config.out / "cache" / "cells" / f"{target.cell_hash}.json").unlink()
    before = snapshot(config.out)
    again = run_bench(config, progress=False)
    after = snapshot(config.out)
    changed = {k for k in after if after[k] != before.get(k)}
    assert changed == {
        f"cache/cells/{target.cell_hash}.json",
        f"cache/cells/{target.cell_hash}.npy",
    }
    assert again.cell("segformer", "at", "pgd", 0.1).miou == target.miou  # type: ignore[union-attr]


def test_more_eps_reuses_trainings(
    finished: tuple[BenchConfig, BenchResults], tmp_path: Path
) -> None:
    config, _ = finished
    trainings = {k: v for k, v in snapshot(config.out).items() if k.startswith("cache/train")}
    wider = replace(config, eps=(0.0, 0.02, 0.05, 0.1))
    results = run_bench(wider, progress=False, overwrite=True)
    assert results.complete
    kept = {k: v for k, v in snapshot(config.out).items() if k.startswith("cache/train")}
    assert kept == trainings


def test_other_config_in_same_out_is_refused(finished: tuple[BenchConfig, BenchResults]) -> None:
    config, _ = finished
    with pytest.raises(ConfigError, match="holds results of a different bench config"):
        run_bench(replace(config, seed=5), progress=False)


def test_unknown_names_fail_before_work(tmp_path: Path) -> None:
    with pytest.raises(UnknownNameError, match="Did you mean 'pgd'"):
        run_bench(tiny_config(tmp_path / "x", attacks=(ComponentSpec("pdg"),)), progress=False)
    assert not (tmp_path / "x" / "cache").exists()


def test_show_and_cli(
    finished: tuple[BenchConfig, BenchResults], capsys: pytest.CaptureFixture[str]
) -> None:
    config, _ = finished
    assert exit_code(["show", str(config.out)]) == 0
    assert "segformer / pgd: mIoU" in capsys.readouterr().out
    assert exit_code(["show", str(config.out), str(config.out)]) == 0
    assert "+0.000" in capsys.readouterr().out


def test_cli_bench_bad_eps_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["bench", "--out", str(tmp_path / "o"), "--eps", "0,-0.1"])
    assert info.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("Error: Expected ") and "eps` in [0, 1]" in err and "-0.1" in err
    assert "Traceback" not in err


def test_unwritable_output_is_a_clear_error(tmp_path: Path) -> None:
    if os.geteuid() == 0:
        blocker = tmp_path / "file"
        blocker.write_text("not a directory")
        out = blocker / "out"
    else:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        out = locked / "out"
    with pytest.raises(Exception) as info:
        run_bench(tiny_config(out), progress=False)
    assert str(out.parent) in str(info.value) or str(out) in str(info.value)


@pytest.mark.slow
def test_kill_9_then_resume_keeps_finished_work(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    reference = run_bench(tiny_config(tmp_path / "reference"), progress=False)
    script = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from bench_helpers import tiny_config\n"
        "from robustseg.bench import run_bench\n"
        "from pathlib import Path\n"
        f"run_bench(tiny_config(Path({str(out)!r})), progress=False)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], env={**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    )
    deadline = time.monotonic() + 240
    # Kill as soon as the first training is finished, in the middle of the grid.
    while time.monotonic() < deadline and proc.poll() is None:
        if list((out / "cache" / "train").glob("*/done.json")):
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = {
        k: v for k, v in snapshot(out).items() if "done.json" in k or k.endswith("best.safetensors")
    }
    assert finished, "the first training should have finished before the kill"
    # Results are written to hidden temporary files and renamed: every visible file is whole.
    for path in out.rglob("*.json"):
        if not path.name.startswith("."):
            json.loads(path.read_text())
    resumed = run_bench(tiny_config(out), progress=False)
    after = snapshot(out)
    assert all(after[k] == v for k, v in finished.items())
    assert [c.miou for c in resumed.cells] == [c.miou for c in reference.cells]
