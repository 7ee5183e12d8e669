"""``robustseg export`` end to end: a checkpoint (and a bench folder's training) to ONNX with
an INT8 copy, the report printed; one ``Error:`` line for a bad checkpoint, a bad
``--input-range`` and a bench folder without ``--training``."""

from __future__ import annotations

import json
from pathlib import Path

import onnx
import pytest
from cli_exit import cli_exit_code as run

from robustseg._digest import file_sha256
from robustseg.datasets.checkpoint_data import training_data_metadata
from robustseg.engine import build_model, save_model
from robustseg.rundir.store import BenchStore

DATA = {"image_size": 32, "num_items": 4}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "model.safetensors"
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    save_model(model, path, metadata=training_data_metadata("synthetic-indoor", DATA))
    return path


def test_export_with_int8_writes_both_files(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "robot.onnx"
    args = ["export", "--checkpoint", str(checkpoint), "--out", str(out), "--image-size", "32",
            "--input-range", "0-255", "--channels", "bgr", "--layout", "nhwc",
            "--int8", "static", "--num-calibration", "2"]  # fmt: skip
    assert run(args) == 0
    printed = capsys.readouterr().out
    int8 = tmp_path / "robot.int8.onnx"
    assert out.is_file() and int8.is_file()
    assert f"sha256 {file_sha256(out)}" in printed and f"sha256 {file_sha256(int8)}" in printed
    assert "parity vs torch: max |logit diff|" in printed and "argmax agreement" in printed
    assert "INT8 static (qdq), 2 calibration images" in printed
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert props["robustseg.layout"] == "nhwc" and props["robustseg.input_range"] == "0-255"
    source = json.loads(props["robustseg.source"])
    assert source == {"checkpoint": checkpoint.as_posix(), "sha256": file_sha256(checkpoint)}


def _error(capsys: pytest.CaptureFixture[str], args: list[str]) -> str:
    assert run(args) == 1
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("Error:")]
    assert len(lines) == 1
    return lines[0]


def test_a_missing_checkpoint_is_one_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["export", "--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "m.onnx")]
    line = _error(capsys, args)
    assert "`--checkpoint`" in line and "does not exist" in line
    assert list(tmp_path.iterdir()) == []


def test_a_bad_input_range_is_named(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["export", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "m.onnx"),
            "--input-range", "0-256"]  # fmt: skip
    line = _error(capsys, args)
    assert "`--input-range`" in line and "'0-256'" in line
    assert list(tmp_path.iterdir()) == []


def test_a_bench_training_is_picked_by_its_labels(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    store = BenchStore(tmp_path / "bench")
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    save_model(model, store.train_dir("h1") / "best.safetensors")
    relative = (store.train_dir("h1") / "best.safetensors").relative_to(store.root).as_posix()
    store.finish_training("h1", {"model": "segformer", "defense": "at", "train_hash": "h1",
                                 "seconds": 0.0, "epochs": 1, "best_val_miou": None,
                                 "checkpoint": relative})  # fmt: skip
    base = ["export", "--checkpoint", str(store.root), "--out", str(tmp_path / "b.onnx")]
    line = _error(capsys, base)
    assert "`--training`" in line and "segformer/at" in line
    assert "segformer/at" in _error(capsys, [*base, "--training", "segformer/none"])
    assert run([*base, "--training", "segformer/at", "--image-size", "32"]) == 0
    assert (tmp_path / "b.onnx").is_file()
