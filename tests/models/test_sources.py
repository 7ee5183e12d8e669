"""Bringing a model: transformers directories, smp weights files, TorchScript, factories,
checkpoints; class mapping; and checkpoints that rebuild without the original files."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
import torch
from hf_dirs import PROC_MEAN, PROC_STD, segformer_dir
from safetensors.torch import save_file
from torch import nn

from robustseg import DATASETS, DEFENSES, MODELS
from robustseg.engine import TrainConfig, build_model, load_model, save_model, train
from robustseg.errors import CheckpointError, ConfigError
from robustseg.models import ClassMap, SegModel
from robustseg.models.transformers_auto import preprocessor_normalization


@pytest.fixture(scope="module")
def hf_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return segformer_dir(tmp_path_factory.mktemp("segformer-16"))


def _train_one_step(model: nn.Module) -> None:
    data = DATASETS.create("synthetic-indoor", split="train", image_size=32, num_items=2)
    config = TrainConfig(epochs=1, batch_size=2, progress=False)
    train(model, DEFENSES.create("none"), data, config=config)


# --------------------------------------------------------------------------- the bug
@pytest.mark.parametrize("entry", ["segformer", "transformers"])
def test_checkpoint_rebuilds_a_non_b0_segformer_without_its_directory(
    entry: str, hf_dir: Path, tmp_path: Path
) -> None:
    copy = shutil.copytree(hf_dir, tmp_path / "dir")
    key = "pretrained" if entry == "segformer" else "source"
    model = build_model(entry, num_classes=2, **{key: str(copy)})
    _train_one_step(model)
    path = save_model(model.eval(), tmp_path / "best.safetensors")
    shutil.rmtree(copy)  # the bench reloads its best checkpoint: DIR is not needed any more
    again, meta = load_model(path)
    assert meta["model"]["architecture"]["config"]["hidden_sizes"] == [16, 32, 64, 128]
    x = torch.rand(2, 3, 32, 40)
    with torch.no_grad():
        assert torch.equal(model(x), again(x))
    # Saved again (e.g. fine-tuned further), the checkpoint still rebuilds.
    twice, _ = load_model(save_model(again, tmp_path / "again.safetensors"))
    with torch.no_grad():
        assert torch.equal(twice(x), again(x))


def test_smp_checkpoint_rebuilds_without_its_weights_file(tmp_path: Path) -> None:
    tiny = dict(MODELS.get("smp").tiny_kwargs)
    source = MODELS.create("smp", num_classes=2, **tiny).eval()
    weights = tmp_path / "user.safetensors"
    save_file({k: v.contiguous() for k, v in source.net.state_dict().items()}, str(weights))
    model = build_model("smp", num_classes=2, weights=str(weights), **tiny).eval()
    path = save_model(model, tmp_path / "m.safetensors")
    weights.unlink()
    again, _ = load_model(path)
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(again(x), source(x))


# --------------------------------------------------------------------------- transformers
def test_transformers_directory_uses_its_preprocessor(hf_dir: Path) -> None:
    model = MODELS.create("transformers", source=str(hf_dir), num_classes=4).eval()
    assert torch.allclose(model.mean.flatten(), torch.tensor(PROC_MEAN))
    assert torch.allclose(model.std.flatten(), torch.tensor(PROC_STD))
    assert model.hf_config.hidden_sizes == [16, 32, 64, 128]
    # The logits are those of the transformers model on the processor's own normalisation.
    x = torch.rand(1, 3, 32, 32)
    normalized = (x - torch.tensor(PROC_MEAN).view(1, 3, 1, 1)) / torch.tensor(PROC_STD).view(
        1, 3, 1, 1
    )
    with torch.no_grad():
        raw = model.net(pixel_values=normalized).logits
        expected = nn.functional.interpolate(raw, size=(32, 32), mode="bilinear")
        assert torch.allclose(model(x), expected, atol=1e-6)
    # Explicit mean/std win over the preprocessor config.
    other = MODELS.create(
        "transformers", source=str(hf_dir), num_classes=4, mean=[0.1] * 3, std=[0.9] * 3
    )
    assert torch.allclose(other.mean.flatten(), torch.tensor([0.1] * 3))


def test_preprocessor_rescale_and_normalize_flags() -> None:
    mean, std = preprocessor_normalization(
        {"do_rescale": False, "image_mean": [127.5] * 3, "image_std": [127.5] * 3}
    )
    assert mean == pytest.approx((0.5,) * 3) and std == pytest.approx((0.5,) * 3)
    mean, std = preprocessor_normalization({"do_normalize": False})
    assert mean == (0.0,) * 3 and std == pytest.approx((1.0,) * 3)
    with pytest.raises(ConfigError, match="image_std"):
        preprocessor_normalization({"image_std": [0.5, 0.5]})


def test_transformers_directory_problems(hf_dir: Path, tmp_path: Path) -> None:
    bare = segformer_dir(tmp_path / "no-processor", processor=False)
    with pytest.raises(ConfigError, match=r"preprocessor_config\.json") as err:
        MODELS.create("transformers", source=str(bare), num_classes=4)
    assert str(bare) in str(err.value) and "mean=" in (err.value.hint or "")
    no_weights = shutil.copytree(hf_dir, tmp_path / "no-weights")
    (no_weights / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="holds no weights") as err:
        MODELS.create("transformers", source=str(no_weights), num_classes=4)
    assert str(no_weights) in str(err.value) and "config.json" in str(err.value)
    with pytest.raises(CheckpointError, match="does not exist"):
        MODELS.create("transformers", source=str(tmp_path / "missing"), num_classes=2)
    with pytest.raises(ConfigError, match="exactly one"):
        MODELS.create("transformers", num_classes=2)
    # A head of another size without class_map: replaced (fine-tuning) ...
    model = MODELS.create("transformers", source=str(hf_dir), num_classes=2)
    assert model(torch.rand(1, 3, 32, 32)).shape == (1, 2, 32, 32)


def test_transformers_hub_id_offline_is_a_quick_clear_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(CheckpointError, match="hub id") as err:
        MODELS.create(
            "transformers",
            source="robustseg-nobody/not-cached",
            num_classes=2,
            mean=[0.5] * 3,
            std=[0.5] * 3,
        )
    assert "HF_HUB_OFFLINE" in (err.value.hint or "")


# --------------------------------------------------------------------------- class mapping
def test_class_map_by_name_keeps_the_model_head(hf_dir: Path) -> None:
    model = MODELS.create(
        "transformers", source=str(hf_dir), num_classes=2, class_map=["*", ["floor", "road"]]
    ).eval()
    assert model.classes is not None and model.classes.groups == [[0, 2], [1, 3]]
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        own = model.net(pixel_values=model.normalize(x)).logits
        own = nn.functional.interpolate(own, size=(32, 32), mode="bilinear")
        mapped = model(x)
    expected = torch.stack([own[:, [0, 2]].logsumexp(1), own[:, [1, 3]].logsumexp(1)], 1)
    assert torch.allclose(mapped, expected, atol=1e-5)
    # Probabilities add up: P(free) = P(floor) + P(road).
    probs = own.softmax(1)
    assert torch.allclose(mapped.softmax(1)[:, 1], probs[:, 1] + probs[:, 3], atol=1e-5)


def test_class_mapped_checkpoint_rebuilds_without_its_directory(
    hf_dir: Path, tmp_path: Path
) -> None:
    copy = shutil.copytree(hf_dir, tmp_path / "dir")
    model = build_model(
        "transformers", source=str(copy), num_classes=2, class_map=["*", ["floor", "road"]]
    ).eval()
    path = save_model(model, tmp_path / "m.safetensors")
    shutil.rmtree(copy)
    again, _ = load_model(path)
    assert again.classes is not None and again.classes.groups == [[0, 2], [1, 3]]
    assert torch.allclose(again.mean.flatten(), torch.tensor(PROC_MEAN))
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(again(x), model(x))


def test_class_map_errors_list_the_model_classes(hf_dir: Path) -> None:
    with pytest.raises(ConfigError, match=r"no class 'flor'\. Did you mean 'floor'") as err:
        MODELS.create("transformers", source=str(hf_dir), num_classes=2, class_map=["*", "flor"])
    assert "wall, floor, sky, road" in (err.value.hint or "")
    names = ["wall", "floor", "sky", "road"]
    with pytest.raises(ConfigError, match="at most one"):
        ClassMap([["floor"], ["floor", "road"]], 2, names)
    with pytest.raises(ConfigError, match="each of the 2"):
        ClassMap(["*"], 2, names)
    with pytest.raises(ConfigError, match=r"0\.\.3"):
        ClassMap(["*", 7], 2, names)
    assert ClassMap({"0": "*", "1": [3]}, 2, names).groups == [[0, 1, 2], [3]]


def test_class_map_on_a_wrapped_module() -> None:
    net = nn.Conv2d(3, 5, 1)
    model = MODELS.create(
        "module", module=net, num_classes=2, class_map=["*", [4]], model_classes=5
    )
    x = torch.rand(1, 3, 8, 8)
    expected = net(model.normalize(x))
    assert torch.allclose(model(x)[:, 1], expected[:, 4], atol=1e-6)
    with pytest.raises(ConfigError, match="model_classes"):
        MODELS.create("module", module=net, num_classes=2, class_map=["*", [4]])


# --------------------------------------------------------------------------- bad outputs
class _Returns(nn.Module):
    def __init__(self, make: Any) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 2, 1)
        self.make = make

    def forward(self, x: torch.Tensor) -> Any:
        return self.make(self.conv(x))


@pytest.mark.parametrize(
    ("make", "said"),
    [
        (lambda y: (y.mean((2, 3)),), r"tensor \[2, 2\]"),
        (lambda y: {"aux": y}, r"keys \['aux'\]|dict with keys \[aux\]"),
        (lambda y: y.mean((2, 3)), r"tensor \[2, 2\]"),
        (lambda y: y[:1], r"tensor \[1, 2, 8, 8\]"),
        (lambda y: "logits", "str"),
    ],
    ids=["tuple-of-vectors", "dict-without-logits", "vectors", "wrong-batch", "a-string"],
)
def test_output_that_is_not_dense_logits_says_what_it_was(make: Any, said: str) -> None:
    model = MODELS.create("module", module=_Returns(make), num_classes=2)
    with pytest.raises(ConfigError, match=said):
        model(torch.rand(2, 3, 8, 8))


# --------------------------------------------------------------------------- smp weights
@pytest.mark.parametrize("layout", ["plain", "module.", "model.", "lightning"])
def test_smp_weights_file_layouts(layout: str, tmp_path: Path) -> None:
    tiny = dict(MODELS.get("smp").tiny_kwargs)
    source = MODELS.create("smp", num_classes=2, **tiny).eval()
    state = source.net.state_dict()
    if layout in ("module.", "model."):
        state = {layout + k: v for k, v in state.items()}
    payload: Any = {"state_dict": state, "epoch": 3} if layout == "lightning" else state
    path = tmp_path / "weights.pth"
    torch.save(payload, path)
    model = MODELS.create("smp", num_classes=2, weights=str(path), **tiny).eval()
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(model(x), source(x))


def test_smp_weights_that_do_not_fit_name_the_keys(tmp_path: Path) -> None:
    tiny = dict(MODELS.get("smp").tiny_kwargs)
    state = MODELS.create("smp", num_classes=3, **tiny).net.state_dict()
    state["extra.weight"] = torch.zeros(1)
    del state["encoder.conv1.weight"]
    path = tmp_path / "w.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    with pytest.raises(CheckpointError) as err:
        MODELS.create("smp", num_classes=2, weights=str(path), **tiny)
    text = str(err.value)
    assert "1 keys missing: encoder.conv1.weight" in text
    assert "1 unexpected keys: extra.weight" in text
    assert "shape mismatches: segmentation_head.0.weight: file [3," in text
    assert str(path) in text
    with pytest.raises(CheckpointError, match="does not exist"):
        MODELS.create("smp", num_classes=2, weights=str(tmp_path / "nope.pt"), **tiny)


# --------------------------------------------------------------------------- torchscript
def test_torchscript_needs_the_opt_in(tmp_path: Path) -> None:
    from robustseg.models._tinynet import TinyConvNet

    path = tmp_path / "net.pt"
    torch.jit.save(torch.jit.script(TinyConvNet(2).eval()), str(path))
    with pytest.raises(ConfigError, match="TorchScript is code") as err:
        MODELS.create("torchscript", path=str(path), num_classes=2)
    assert "trust_code" in str(err.value)
    model = MODELS.create("torchscript", path=str(path), num_classes=2, trust_code="yes")
    assert model(torch.rand(1, 3, 16, 16)).shape == (1, 2, 16, 16)
    with pytest.raises(ConfigError, match="forward hooks"):
        MODELS.create(
            "torchscript",
            path=str(path),
            num_classes=2,
            trust_code=True,
            layer_aliases={"decoder": "decoder"},
        )


# --------------------------------------------------------------------------- factory
def segmodel_factory(num_classes: int, width: int = 4) -> SegModel:
    """A factory of 'user code' returning a SegModel (used through the `factory` entry)."""
    return MODELS.create("module", module=nn.Conv2d(3, num_classes, 1), num_classes=num_classes)


def not_a_module(num_classes: int) -> str:
    return "nope"


def test_factory_entry(tmp_path: Path) -> None:
    here = f"{__name__}:segmodel_factory"
    model = build_model("factory", factory=here, num_classes=2, args={"width": 8})
    assert isinstance(model, SegModel) and model.num_classes == 2
    again, _ = load_model(save_model(model, tmp_path / "f.safetensors"))
    x = torch.rand(1, 3, 8, 8)
    with torch.no_grad():
        assert torch.equal(again(x), model(x))
    with pytest.raises(ConfigError, match="returned str"):
        MODELS.create("factory", factory=f"{__name__}:not_a_module", num_classes=2)
    with pytest.raises(ConfigError, match="has no `missing`"):
        MODELS.create("factory", factory=f"{__name__}:missing", num_classes=2)
    with pytest.raises(ConfigError, match=r"package\.module:function"):
        MODELS.create("factory", factory="no-colon", num_classes=2)
    with pytest.raises(ConfigError, match="Cannot import"):
        MODELS.create("factory", factory="robustseg_no_such_module:f", num_classes=2)


# --------------------------------------------------------------------------- checkpoint
def test_checkpoint_entry_takes_a_run_folder(tmp_path: Path) -> None:
    model = build_model("segformer", variant="tiny", num_classes=2, seed=1).eval()
    run = tmp_path / "run"
    save_model(model, run / "best.safetensors")
    x = torch.rand(1, 3, 32, 32)
    for path in (run, run / "best", run / "best.json", run / "best.safetensors"):
        loaded = MODELS.create("checkpoint", path=str(path), num_classes=2).eval()
        with torch.no_grad():
            assert torch.equal(loaded(x), model(x))
    with pytest.raises(ConfigError, match="num_classes"):
        MODELS.create("checkpoint", path=str(run), num_classes=3)
    with pytest.raises(CheckpointError, match=r"best\.safetensors or last\.safetensors"):
        MODELS.create("checkpoint", path=str(tmp_path), num_classes=2)
