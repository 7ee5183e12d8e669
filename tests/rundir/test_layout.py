"""The run directory's layout: every path of a bench output directory from one place."""

from __future__ import annotations

from pathlib import Path

import pytest

from robustseg.errors import ConfigError
from robustseg.rundir.layout import RunDir
from robustseg.rundir.store import BenchStore


def test_every_path_of_the_layout(tmp_path: Path) -> None:
    run = RunDir(tmp_path)
    relative = {
        "bench": run.bench_json,
        "results": run.results_json,
        "stamp": run.reports_stamp,
        "page": run.report_file("report.html"),
        "done": run.training_done("t1"),
        "log": run.metrics_log("t1"),
        "json": run.cell_json("c1"),
        "npy": run.cell_npy("c1"),
        "gallery": run.gallery("c1"),
        "fitted": run.fitted_path("c1"),
        "patch": run.patch_png("c1"),
        "scenes": run.scenes_png("c1"),
        "universal": run.universal_png("c1"),
        "worker": run.worker_log("host/3"),
    }
    assert {k: p.relative_to(tmp_path).as_posix() for k, p in relative.items()} == {
        "bench": "bench.json",
        "results": "results.json",
        "stamp": ".reports.json",
        "page": "report.html",
        "done": "cache/train/t1/done.json",
        "log": "cache/train/t1/metrics.jsonl",
        "json": "cache/cells/c1.json",
        "npy": "cache/cells/c1.npy",
        "gallery": "cache/cells/c1.gallery.npz",
        "fitted": "cache/cells/c1.fitted.safetensors",
        "patch": "cache/cells/c1.patch.png",
        "scenes": "cache/cells/c1.scenes.png",
        "universal": "cache/cells/c1.universal.png",
        "worker": "cache/workers/host_3.jsonl",
    }
    assert run.claims == tmp_path / "cache" / "claims"


def test_of_takes_the_directory_or_its_results_json(tmp_path: Path) -> None:
    assert RunDir.of(tmp_path).root == tmp_path
    (tmp_path / "results.json").write_text("{}")
    assert RunDir.of(tmp_path / "results.json").root == tmp_path
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(ConfigError, match=r"but got the file .*other\.json"):
        RunDir.of(tmp_path / "other.json")
    with pytest.raises(ConfigError, match=r"No bench results at .*absent"):
        RunDir.of(tmp_path / "absent")


def test_the_reports_stamp_is_forgotten_when_the_cache_changes(tmp_path: Path) -> None:
    store = BenchStore(tmp_path)
    (tmp_path / "report.html").write_text("<html>")
    store.record_reports("k1")
    assert store.reports_current("k1") and not store.reports_current("k2")
    store.forget_reports()
    assert not store.reports_current("k1") and not store.reports_stamp.exists()
    store.forget_reports()  # twice is fine
    assert not store.reports_stamp.exists()


def test_a_config_of_another_hash_is_refused_unless_overwriting(tmp_path: Path) -> None:
    store = BenchStore(tmp_path)
    store.claim({"epochs": 1}, "h1", overwrite=False)
    assert store.claimed_config() == {"config_hash": "h1", "config": {"epochs": 1}}
    with pytest.raises(ConfigError, match="different bench config"):
        store.claim({"epochs": 2}, "h2", overwrite=False)
    store.claim({"epochs": 2}, "h2", overwrite=True)
    assert store.claimed_config()["config_hash"] == "h2"
    store.bench_json.write_text("[broken")
    with pytest.raises(ConfigError, match=r"Cannot read .*bench\.json"):
        store.claimed_config()
