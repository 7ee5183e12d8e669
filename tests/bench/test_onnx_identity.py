"""An onnx entry's cache key holds its file's content: the external-data files too."""

from __future__ import annotations

from pathlib import Path

import pytest

from robustseg.bench import ComponentSpec
from robustseg.bench.identity import model_identity
from robustseg.models.onnx.entry import tiny_files

onnx = pytest.importorskip("onnx")


def _external(tmp_path: Path) -> Path:
    """The tiny file re-saved with its weights in ``tiny.weights`` beside it."""
    graph = onnx.load(tiny_files(tmp_path, 2)["path"])
    path = tmp_path / "tiny.onnx"
    onnx.save(graph, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
              location="tiny.weights", size_threshold=0)  # fmt: skip
    return path


def test_external_data_is_part_of_the_key(tmp_path: Path) -> None:
    path = _external(tmp_path)
    spec = ComponentSpec("onnx", {"path": str(path)})
    before = model_identity(spec, 2)
    content = before["args"]["path"]
    assert set(content["external_data"]) == {"tiny.weights"}
    weights = tmp_path / "tiny.weights"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF  # other weights, the same .onnx file
    weights.write_bytes(bytes(data))
    after = model_identity(spec, 2)
    assert after["args"]["path"]["local_content"] == content["local_content"]
    assert after != before


def test_a_file_without_external_data_keeps_its_key_shape(tmp_path: Path) -> None:
    path = tiny_files(tmp_path, 2)["path"]
    identity = model_identity(ComponentSpec("onnx", {"path": path}), 2)
    assert set(identity["args"]["path"]) == {"local_content"}  # keys of older runs stay valid
