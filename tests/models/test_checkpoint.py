"""Checkpoints: identical predictions after reloading, clear errors for foreign or broken files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from robustseg import MODELS
from robustseg.engine import (
    build_model,
    load_model,
    load_state,
    model_spec,
    read_metadata,
    save_model,
)
from robustseg.errors import CheckpointError, ConfigError
from robustseg.models.safetensors_file import recorded_digest


@pytest.mark.parametrize("name", ["segformer", "deeplabv3"])
def test_reload_gives_identical_predictions(name: str, tmp_path: Path) -> None:
    kwargs = dict(MODELS.get(name).tiny_kwargs)
    model = build_model(name, num_classes=2, seed=3, **kwargs)
    # Train-mode forwards change BatchNorm buffers: the checkpoint must carry them.
    model.train()
    with torch.no_grad():
        model(torch.rand(2, 3, 40, 40))
    model.eval()
    path = save_model(model, tmp_path / "m.safetensors", metadata={"note": "hello"})
    again, meta = load_model(path)
    assert not again.training
    assert meta["note"] == "hello"
    assert meta["model"] == {
        "name": name,
        "kwargs": {"num_classes": 2, **kwargs},
        "class": f"{type(model).__module__}.{type(model).__qualname__}",
        "num_classes": 2,
        "architecture": json.loads(json.dumps(model.architecture())),
    }
    assert again._robustseg_spec == model._robustseg_spec
    assert (
        model_spec(again) == model_spec(model) == {"name": name, "kwargs": meta["model"]["kwargs"]}
    )
    x = torch.rand(2, 3, 40, 56)
    with torch.no_grad():
        assert torch.equal(model(x), again(x))
    sidecar = json.loads(path.with_suffix(".json").read_text())
    # The sidecar is the metadata, with the checkpoint's content digest and its own.
    assert sidecar.pop("content_sha256") == recorded_digest(path)
    assert set(sidecar.pop("record_sha256")) <= set("0123456789abcdef")
    assert sidecar == read_metadata(path)
    # The sidecar path works as well.
    assert torch.equal(load_model(path.with_suffix(".json"))[0](x), again(x))


def test_build_model_seed_and_spec() -> None:
    a = build_model("segformer", variant="tiny", num_classes=2, seed=1)
    b = build_model("segformer", variant="tiny", num_classes=2, seed=1)
    c = build_model("segformer", variant="tiny", num_classes=2, seed=2)
    first = next(iter(a.state_dict()))
    assert torch.equal(a.state_dict()[first], b.state_dict()[first])
    assert not torch.equal(
        a.state_dict()["net.decode_head.classifier.weight"],
        c.state_dict()["net.decode_head.classifier.weight"],
    )
    # MODELS.create records the spec; checkpoints store it as `name` + `kwargs`.
    assert a._robustseg_spec == {"name": "segformer", "args": {"variant": "tiny", "num_classes": 2}}
    assert model_spec(a) == {"name": "segformer", "kwargs": {"variant": "tiny", "num_classes": 2}}
    with pytest.raises(ConfigError, match="seed"):
        build_model("segformer", variant="tiny", num_classes=2, seed="1")


def test_checkpoint_of_another_model(tmp_path: Path) -> None:
    segformer = build_model("segformer", variant="tiny", num_classes=2)
    path = save_model(segformer, tmp_path / "seg.safetensors")
    deeplab = build_model("deeplabv3", num_classes=2, **MODELS.get("deeplabv3").tiny_kwargs)
    with pytest.raises(CheckpointError, match="does not fit") as info:
        load_state(deeplab, path)
    assert "segformer" in str(info.value)
    three = build_model("segformer", variant="tiny", num_classes=3)
    with pytest.raises(CheckpointError, match="shape mismatch"):
        load_state(three, path)


def test_recorded_spec_that_no_longer_fits(tmp_path: Path) -> None:
    model = build_model("segformer", variant="tiny", num_classes=2)
    model._robustseg_spec = {"name": "segformer", "args": {"variant": "tiny", "num_classes": 4}}
    path = save_model(model, tmp_path / "m.safetensors")
    with pytest.raises(CheckpointError, match="does not fit"):
        load_model(path)
    # The recorded architecture replaces `variant`; an argument the model lacks cannot.
    model._robustseg_spec = {"name": "segformer", "args": {"depth": 9, "num_classes": 2}}
    path = save_model(model, tmp_path / "m.safetensors")
    with pytest.raises(CheckpointError, match="Cannot rebuild"):
        load_model(path)


def test_corrupt_and_foreign_files(tmp_path: Path) -> None:
    model = build_model("segformer", variant="tiny", num_classes=2)
    good = save_model(model, tmp_path / "good.safetensors").read_bytes()
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(good[: len(good) // 2])
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00\x01 not a checkpoint at all" * 10)
    empty = tmp_path / "empty.safetensors"
    empty.write_bytes(b"")
    for path in (truncated, garbage, empty):
        with pytest.raises(CheckpointError, match=path.name):
            load_model(path)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_model(tmp_path / "missing.safetensors")
    plain = tmp_path / "plain.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(plain))
    with pytest.raises(CheckpointError, match="no robustseg metadata"):
        load_model(plain)
    # A plain state_dict file still loads into a model built by hand.
    other = build_model("segformer", variant="tiny", num_classes=2, seed=9)
    assert load_state(other, plain) == {}
    with pytest.raises(CheckpointError, match=r"\.safetensors"):
        save_model(model, tmp_path / "model.pt")


def test_model_without_spec(tmp_path: Path) -> None:
    net = torch.nn.Conv2d(3, 2, 3, padding=1)
    model = build_model("module", module=net, num_classes=2)
    assert model_spec(model) is None  # an nn.Module argument cannot be written down
    path = save_model(model, tmp_path / "m.safetensors")
    with pytest.raises(CheckpointError, match="does not record how to build"):
        load_model(path)
    again = build_model("module", module=torch.nn.Conv2d(3, 2, 3, padding=1), num_classes=2)
    load_state(again, path)
    x = torch.rand(1, 3, 16, 16)
    assert torch.equal(model(x), again(x))


def test_checkpoint_written_before_models_recorded_their_spec_still_loads(tmp_path: Path) -> None:
    # The on-disk format: `model.name` + `model.kwargs` in the safetensors header, as every
    # robustseg checkpoint has recorded it; written here by hand, without save_model.
    model = build_model("segformer", variant="tiny", num_classes=2, seed=4).eval()
    old = {
        "format": "robustseg-checkpoint/1",
        "model": {
            "name": "segformer",
            "kwargs": {"variant": "tiny", "num_classes": 2},
            "class": "robustseg.models.segformer.SegFormer",
            "num_classes": 2,
        },
    }
    path = tmp_path / "old.safetensors"
    tensors = {k: v.contiguous() for k, v in model.state_dict().items()}
    save_file(tensors, str(path), metadata={"robustseg": json.dumps(old)})
    again, meta = load_model(path)
    assert meta["model"]["kwargs"] == {"variant": "tiny", "num_classes": 2}
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(model(x), again(x))
    # Saved again, it records the same spec, and now the architecture too.
    new = read_metadata(save_model(again, tmp_path / "new.safetensors"))["model"]
    assert new == {**old["model"], "architecture": json.loads(json.dumps(again.architecture()))}


def test_load_model_keeps_the_recorded_pretrained_argument(tmp_path: Path) -> None:
    model = build_model("segformer", variant="tiny", num_classes=2, seed=5)
    # As if it had been made from local weights: the checkpoint holds the trained weights.
    model._robustseg_spec["args"]["pretrained"] = str(tmp_path / "weights")
    path = save_model(model, tmp_path / "m.safetensors")
    again, _ = load_model(path)  # rebuilt with pretrained=None: nothing is read or downloaded
    assert model_spec(again) == model_spec(model)
    assert model_spec(again)["kwargs"]["pretrained"] == str(tmp_path / "weights")


def test_model_made_by_the_registry_reloads_from_its_checkpoint(tmp_path: Path) -> None:
    # One way to make a model: MODELS.create records the spec that load_model rebuilds from.
    model = MODELS.create("segformer", variant="tiny", num_classes=2).eval()
    path = save_model(model, tmp_path / "m.safetensors")
    recorded = read_metadata(path)["model"]
    assert (recorded["name"], recorded["kwargs"]["variant"]) == ("segformer", "tiny")
    again, _ = load_model(path)
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(model(x), again(x))


def test_metadata_follows_the_one_json_policy(tmp_path: Path) -> None:
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    extra = {"dtype": torch.float16, "shape": (2, 3), "lr": torch.tensor(0.5), "nan": float("nan")}
    path = save_model(model, tmp_path / "m.safetensors", metadata={"extra": extra})
    written = json.loads(path.with_suffix(".json").read_text())["extra"]
    assert written == {"dtype": "torch.float16", "shape": [2, 3], "lr": 0.5, "nan": None}
    assert read_metadata(path)["extra"] == written
    with pytest.raises(TypeError, match=r"\['extra'\]\['net'\] is a Linear"):
        save_model(
            model, tmp_path / "bad.safetensors", metadata={"extra": {"net": torch.nn.Linear(1, 1)}}
        )
    assert not (tmp_path / "bad.safetensors").exists()
