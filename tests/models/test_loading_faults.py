"""Models from outside that cannot be what they claim: refused with one line naming the fault.

Each case scored a different network than the one given, or raised a traceback, before."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from hf_dirs import segformer_dir

from robustseg import MODELS
from robustseg.engine import prepare_as_is
from robustseg.errors import CheckpointError, ConfigError


@pytest.fixture(scope="module")
def hf_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4-class SegFormer saved with save_pretrained, with its image processor."""
    return segformer_dir(tmp_path_factory.mktemp("segformer-4"))


def _edited(hf_dir: Path, tmp_path: Path, **fields: object) -> Path:
    copy = Path(shutil.copytree(hf_dir, tmp_path / "edited"))
    config = json.loads((copy / "config.json").read_text())
    config.update(fields)
    (copy / "config.json").write_text(json.dumps(config))
    return copy


def test_as_is_refuses_a_replaced_head(hf_dir: Path, tmp_path: Path) -> None:
    """4 model classes on 2-class data without class_map: the head would be random."""
    model = MODELS.create("transformers", num_classes=2, source=str(hf_dir))
    assert model.replaced_head == ("decode_head.classifier.bias", "decode_head.classifier.weight")
    with pytest.raises(ConfigError, match=r"as-is.*random") as caught:
        prepare_as_is(model, tmp_path / "as-is")
    assert "class_map" in str(caught.value.hint)
    assert not (tmp_path / "as-is").exists()
    # With class_map the model keeps its own head and is evaluated as it is.
    mapped = MODELS.create(
        "transformers", num_classes=2, source=str(hf_dir), class_map=["*", "floor"]
    )
    assert mapped.replaced_head == ()
    assert prepare_as_is(mapped, tmp_path / "mapped").epochs_completed == 0


def test_a_config_that_does_not_fit_its_weights_is_refused(hf_dir: Path, tmp_path: Path) -> None:
    edited = _edited(hf_dir, tmp_path, hidden_sizes=[24, 32, 64, 128])
    with pytest.raises(CheckpointError, match="does not fit its weights") as caught:
        MODELS.create("transformers", num_classes=4, source=str(edited))
    message = str(caught.value)
    assert "`source`" in message and "segformer.stages" in message and "[16" in message


def test_a_fitting_config_loads_without_replacing_anything(hf_dir: Path) -> None:
    model = MODELS.create("transformers", num_classes=4, source=str(hf_dir))
    assert model.replaced_head == ()


def test_duplicate_class_names_are_ambiguous(hf_dir: Path, tmp_path: Path) -> None:
    edited = _edited(hf_dir, tmp_path, id2label={"0": "wall", "1": "wall", "2": "sky", "3": "road"})
    with pytest.raises(ConfigError, match=r"'wall'.*classes \[0, 1\].*ambiguous"):
        MODELS.create("transformers", num_classes=2, source=str(edited), class_map=["*", "wall"])
    # By index it is not ambiguous.
    model = MODELS.create(
        "transformers", num_classes=2, source=str(edited), class_map=["*", [0, 1]]
    )
    assert model.classes is not None and model.classes.groups == [[2, 3], [0, 1]]


def test_truncated_weights_are_one_clear_error(hf_dir: Path, tmp_path: Path) -> None:
    copy = Path(shutil.copytree(hf_dir, tmp_path / "truncated"))
    weights = copy / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="damaged or truncated") as caught:
        MODELS.create("transformers", num_classes=4, source=str(copy))
    assert "`source`" in str(caught.value)


@pytest.mark.parametrize("kind", ["missing", "no-config"])
def test_a_bad_source_directory_names_source(kind: str, tmp_path: Path) -> None:
    folder = tmp_path / "model"
    if kind == "no-config":
        folder.mkdir()
    with pytest.raises(CheckpointError) as caught:
        MODELS.create("transformers", num_classes=2, source=str(folder))
    assert "`source`" in str(caught.value) and "`pretrained`" not in str(caught.value)
