"""The ``onnx`` entry's errors: each bad file or argument gets one clear message."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from onnx_entry_helpers import TwoOutputs, export, tiny, tiny_file

from robustseg.engine import build_model
from robustseg.errors import CheckpointError, ConfigError
from robustseg.models.onnx import entry as onnx_entry

onnx = pytest.importorskip("onnx")


def _build(path: Path, **options: object) -> object:
    return build_model("onnx", path=str(path), num_classes=2, **options)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"nope.onnx.*does not exist"):
        _build(tmp_path / "nope.onnx")


def test_not_onnx(tmp_path: Path) -> None:
    path = tmp_path / "notes.onnx"
    path.write_text("these are not the weights you are looking for\n" * 20)
    with pytest.raises(CheckpointError, match=r"notes.onnx.*not an ONNX model"):
        _build(path)


def test_truncated(tmp_path: Path) -> None:
    path = tiny_file(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"tiny_2.onnx.*truncated"):
        _build(path)


def test_missing_external_data(tmp_path: Path) -> None:
    graph = onnx.load(str(tiny_file(tmp_path)))
    path = tmp_path / "external.onnx"
    onnx.save(graph, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
              location="external.weights", size_threshold=0)  # fmt: skip
    assert _build(path).describe()["external_data"] == ["external.weights"]
    (tmp_path / "external.weights").unlink()
    with pytest.raises(CheckpointError, match=r"external-data file 'external.weights'.*missing"):
        _build(path)


def test_parity_failure_prints_both_numbers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A converter that computes something else than the file is refused, with numbers."""
    convert = onnx_entry._convert

    def wrong(graph: object, source: str, keep: object = ()) -> torch.nn.Module:
        module = convert(graph, source, keep)
        with torch.no_grad():
            module.get_submodule("head/Conv").bias.add_(0.5)
        return module

    monkeypatch.setattr(onnx_entry, "_convert", wrong)
    pattern = r"max abs logit difference 0\.5 \(parity_tolerance 0\.001\), argmax agreement"
    with pytest.raises(CheckpointError, match=pattern):
        _build(tiny_file(tmp_path))
    assert (
        _build(tiny_file(tmp_path), parity_tolerance=1.0).describe()["parity"]["parity_tolerance"]
        == 1.0
    )


def test_layout_mismatch_names_both(tmp_path: Path) -> None:
    path = tiny_file(tmp_path, dynamic=False)  # [1, 3, 32, 32]
    with pytest.raises(ConfigError, match=r"take NHWC images.*input shape is \[1, 3, 32, 32\]"):
        _build(path, layout="nhwc")


def test_several_outputs_need_output_name(tmp_path: Path) -> None:
    path = export(TwoOutputs(tiny()), tmp_path / "two.onnx", output_names=["logits", "feats"])
    with pytest.raises(ConfigError, match=r"2 outputs \['logits', 'feats'\]; give `output_name`"):
        _build(path)
    with pytest.raises(ConfigError, match="Did you mean 'logits'"):
        _build(path, output_name="logit")
    assert _build(path, output_name="logits").describe()["output"]["name"] == "logits"


def test_bad_convention_value(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"`channels` to be 'rgb' or 'bgr', but got 'gbr'"):
        _build(tiny_file(tmp_path), channels="gbr")
    with pytest.raises(ConfigError, match="`fixed_size` to be one of"):
        _build(tiny_file(tmp_path), fixed_size="crop")


def test_unknown_layer_alias(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="Did you mean 'head/Conv'"):
        _build(tiny_file(tmp_path), layer_aliases={"decoder": "head/Cnv"})
