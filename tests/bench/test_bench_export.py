"""The bench's ``export`` key: each training's best checkpoint is exported (and quantised)
into OUT/exports, recorded in the training record; a rerun keeps the files, and the key
changes no cache key."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import pytest
from bench_helpers import tiny_config

from robustseg._digest import file_sha256
from robustseg.bench import ComponentSpec, run_bench
from robustseg.bench.config import from_mapping
from robustseg.bench.identity import config_hash
from robustseg.errors import ConfigError
from robustseg.export.metadata import source_digest


def _config(out: Path, **changes: object):  # type: ignore[no-untyped-def]
    return tiny_config(
        out, defenses=(ComponentSpec("none"),), attacks=(ComponentSpec("fgsm"),), eps=(0.0,),
        **changes,
    )  # fmt: skip


def test_the_export_key_writes_records_and_keeps_the_exports(tmp_path: Path) -> None:
    config = _config(tmp_path / "r", export={"int8": "dynamic"})
    results = run_bench(config, progress=False)
    (training,) = results.trainings
    export = training.export
    assert export is not None
    onnx_file = tmp_path / "r" / export["path"]
    int8_file = tmp_path / "r" / export["int8"]["path"]
    assert export["path"] == "exports/segformer__none.onnx"
    assert int8_file.name == "segformer__none.int8.onnx"
    assert export["sha256"] == file_sha256(onnx_file)
    assert export["int8"]["sha256"] == file_sha256(int8_file)
    checkpoint = tmp_path / "r" / training.checkpoint
    assert export["source_sha256"] == file_sha256(checkpoint) == source_digest(onnx_file)
    assert export["parity"]["max_abs_diff"] <= 1e-4
    assert 0.0 <= export["int8"]["parity"]["argmax_agreement"] <= 1.0
    stamps = {p: os.stat(p).st_mtime_ns for p in (onnx_file, int8_file)}
    again = run_bench(config, progress=False)
    assert again.trainings[0].export == export
    assert {p: os.stat(p).st_mtime_ns for p in stamps} == stamps  # kept, not written again


def test_the_export_key_changes_no_cache_key(tmp_path: Path) -> None:
    plain = _config(tmp_path / "r")
    assert config_hash(replace(plain, export={"opset": 17})) == config_hash(plain)
    assert "export" not in run_bench(plain, progress=False).trainings[0].to_dict()
    assert not (tmp_path / "r" / "exports").exists()


def test_bad_export_values_are_named() -> None:
    assert from_mapping({"export": True}).export["opset"] == 17  # type: ignore[index]
    with pytest.raises(ConfigError, match=r"export\.int8"):
        from_mapping({"export": {"int8": "int4"}})
    with pytest.raises(ConfigError, match=r"export\.opst.*export\.opset"):
        from_mapping({"export": {"opst": 17}})
