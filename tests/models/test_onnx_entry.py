"""The ``onnx`` model entry: an exported network gives the same logits, gradients, attacks,
conventions, fixed sizes, checkpoints and runtime scores."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from onnx_entry_helpers import Deployed, export, sensitive, tiny, tiny_file

from robustseg import ATTACKS, DATASETS
from robustseg.engine import build_model, evaluate, load_model, save_model
from robustseg.models import wrap_module

onnx = pytest.importorskip("onnx")


def _images(batch: int = 2, size: tuple[int, int] = (40, 48), seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, 3, *size, generator=torch.Generator().manual_seed(seed))


def _reference(num_classes: int = 2) -> torch.nn.Module:
    """The tiny network in pixel space (no normalisation), as the exported graph is."""
    return wrap_module(tiny(num_classes), num_classes, mean=(0, 0, 0), std=(1, 1, 1)).eval()


def test_tiny_network_logits_match_the_torch_model(tmp_path: Path) -> None:
    entry = build_model("onnx", path=str(tiny_file(tmp_path)), num_classes=2).eval()
    x = _images()
    with torch.no_grad():
        assert (entry(x) - _reference()(x)).abs().max() < 1e-4


@pytest.mark.slow
def test_segformer_logits_match_the_torch_model(tmp_path: Path) -> None:
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()
    path = export(model, tmp_path / "segformer.onnx")
    entry = build_model("onnx", path=str(path), num_classes=2).eval()
    x = _images(size=(32, 32))
    with torch.no_grad():
        assert (entry(x) - model(x)).abs().max() < 1e-4
    info = entry.describe()
    assert info["parity"]["max_abs_logit_diff"] <= info["parity"]["parity_tolerance"] == 1e-3
    assert info["quantized"] is False and info["opsets"] == {"ai.onnx": 16}
    assert info["producer"]["name"] == "pytorch" and len(info["sha256"]) == 64
    assert info["converter"].startswith("onnx2torch ")


def test_pgd_through_the_entry_changes_predictions(tmp_path: Path) -> None:
    path = export(sensitive(), tmp_path / "sensitive.onnx")
    entry = build_model("onnx", path=str(path), num_classes=2).eval()
    x = _images()
    with torch.no_grad():
        labels = entry(x).argmax(1)
    adv = ATTACKS.create("pgd", eps=0.05, steps=2)(entry, x, labels)
    assert (adv - x).abs().max() <= 0.05 + 1e-6
    with torch.no_grad():
        assert (entry(adv).argmax(1) != labels).any()


def test_convention_from_arguments_and_from_metadata(tmp_path: Path) -> None:
    """An NHWC, BGR, 0-255 graph normalising with its own mean/std, of static size 32."""
    net = Deployed(tiny())
    path = export(net, tmp_path / "robot.onnx", example=torch.rand(1, 32, 32, 3), dynamic=False)
    plain = net.net
    x = _images(batch=3, size=(32, 32))
    reference = plain((x.flip(1) * 255 - net.mean) / net.std)
    given = {"value_range": "0-255", "channels": "bgr", "layout": "nhwc"}
    entry = build_model("onnx", path=str(path), num_classes=2, **given).eval()
    with torch.no_grad():
        assert (
            entry(x) - F.interpolate(reference, size=(32, 32), mode="bilinear")
        ).abs().max() < 1e-4
    assert entry.describe()["input"]["convention"]["sources"]["layout"] == "argument"
    graph = onnx.load(str(path))
    for key, value in (("input_range", "0-255"), ("channels", "bgr"), ("layout", "nhwc")):
        graph.metadata_props.add(key=f"robustseg.{key}", value=value)
    onnx.save(graph, str(tmp_path / "with_metadata.onnx"))
    again = build_model("onnx", path=str(tmp_path / "with_metadata.onnx"), num_classes=2).eval()
    convention = again.describe()["input"]["convention"]
    assert convention["value_range"] == "0-255" and convention["layout"] == "nhwc"
    assert convention["sources"]["channels"] == "file metadata"
    assert convention["sources"]["mean"] == "default"
    with torch.no_grad():
        assert torch.allclose(again(x), entry(x), atol=1e-5)


def test_fixed_size_graph_resizes_or_slides(tmp_path: Path) -> None:
    path = tiny_file(tmp_path, dynamic=False)  # static [1, 3, 32, 32]
    x = _images(batch=2, size=(40, 56))
    entry = build_model("onnx", path=str(path), num_classes=2).eval()
    assert entry.describe()["fixed_size"] == {"size": [32, 32], "policy": "resize"}
    resized = F.interpolate(x, size=(32, 32), mode="bilinear", align_corners=False)
    with torch.no_grad():
        expected = F.interpolate(tiny()(resized), size=(40, 56), mode="bilinear")
        assert (entry(x) - expected).abs().max() < 1e-4
    window = build_model("onnx", path=str(path), num_classes=2, fixed_size="window").eval()
    assert window.describe()["fixed_size"]["policy"] == "window"
    with torch.no_grad():
        assert window(x).shape == (2, 2, 40, 56)


def test_fine_tuned_entry_saves_and_loads(tmp_path: Path) -> None:
    model = build_model("onnx", path=str(tiny_file(tmp_path)), num_classes=2)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    x, labels = (
        _images(),
        torch.randint(0, 2, (2, 40, 48), generator=torch.Generator().manual_seed(1)),
    )
    for _ in range(2):
        optimizer.zero_grad()
        F.cross_entropy(model(x), labels).backward()
        optimizer.step()
    model.eval()
    save_model(model, tmp_path / "tuned.safetensors")
    loaded, _ = load_model(tmp_path / "tuned.safetensors")
    with torch.no_grad():
        assert torch.equal(loaded.eval()(x), model(x))
        assert not torch.allclose(model(x), _reference()(x), atol=1e-4)  # it did train


def test_score_with_onnxruntime_scores_the_same_images(tmp_path: Path) -> None:
    path = tiny_file(tmp_path)
    entry = build_model("onnx", path=str(path), num_classes=2, score_with="onnxruntime")
    x = _images()
    with torch.no_grad():
        assert (entry.runtime_scorer(x) - entry.eval()(x)).abs().max() < 1e-4
    data = DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=4, seed=3)
    result = evaluate(entry, data, attack=ATTACKS.create("pgd", eps=0.05, steps=2), batch_size=2)
    assert result.scored_with == "onnxruntime"
    runtime = result.runtime_per_image_confusion
    assert runtime is not None and runtime.shape == result.per_image_confusion.shape
    assert int(runtime.sum()) == int(result.per_image_confusion.sum())
    plain = evaluate(build_model("onnx", path=str(path), num_classes=2), data, batch_size=2)
    assert plain.runtime_per_image_confusion is None and plain.scored_with is None


def test_runtime_scores_each_image_as_if_alone(tmp_path: Path) -> None:
    """A dynamically quantised file's activation ranges come from its whole input: scored in
    a batch, an image's logits would depend on the others; the robot runs one at a time."""
    quantization = pytest.importorskip("onnxruntime.quantization")
    path = tiny_file(tmp_path)
    int8 = tmp_path / "tiny.int8.onnx"
    quantization.quantize_dynamic(str(path), str(int8), op_types_to_quantize=["Conv"])
    entry = build_model("onnx", path=str(int8), num_classes=2, score_with="onnxruntime")
    dark, bright = 0.1 * _images(1, seed=1), _images(1, seed=2).clamp(min=0.5)
    scorer = entry.runtime_scorer
    alone = scorer(dark)
    together = scorer(torch.cat([dark, bright]))
    assert torch.equal(together[:1], alone)
    assert not torch.equal(scorer.model(torch.cat([dark, bright]))[:1], alone)  # the batch would
