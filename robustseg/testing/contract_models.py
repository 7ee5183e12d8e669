"""The model contract, checked for every selected entry of ``MODELS``.

Each model is built from its factory's ``tiny_kwargs`` with ``num_classes=3``; an entry that
needs a file (a TorchScript file, a checkpoint) has ``tiny_files(folder, num_classes)`` instead,
which writes one into a temporary folder and returns the arguments. An entry whose networks
take no forward hooks (TorchScript) declares ``taps_layers = False`` and skips the hidden-layer
checks only.
"""

from __future__ import annotations

import re
import tempfile
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import nn

from robustseg import MODELS
from robustseg.errors import ConfigError
from robustseg.models import SegModel
from robustseg.registry import SPEC_ATTRIBUTE
from robustseg.testing.expect import expect
from robustseg.testing.selection import contract_names

NUM_CLASSES = 3
MODEL_NAMES = contract_names("models")
SIZES = [(64, 64), (50, 70)]
STAGE = re.compile(r"^encoder\.stage(\d+)$")


_FILES = Path(tempfile.mkdtemp(prefix="robustseg-contract-"))


def tiny_args(name: str, num_classes: int = NUM_CLASSES) -> dict[str, Any]:
    """The entry's test arguments: ``tiny_kwargs``, plus the files ``tiny_files`` writes."""
    factory = MODELS.get(name)
    kwargs = dict(getattr(factory, "tiny_kwargs", {}))
    make_files = getattr(factory, "tiny_files", None)
    if make_files is not None:
        kwargs.update(make_files(_FILES, num_classes if isinstance(num_classes, int) else 2))
    return kwargs


def build(name: str) -> SegModel:
    kwargs = tiny_args(name)
    torch.manual_seed(0)
    model: SegModel = MODELS.create(name, **kwargs, num_classes=NUM_CLASSES)
    return model


def _entry_name(model: SegModel) -> str:
    """The ``MODELS`` name the model was created by."""
    return str(getattr(model, SPEC_ATTRIBUTE)["name"])


def require_taps(model: SegModel) -> None:
    name = _entry_name(model)
    if not getattr(MODELS.get(name), "taps_layers", True):
        pytest.skip(f"model '{name}' declares that it has no hidden layers to tap")


@pytest.fixture(scope="module", params=MODEL_NAMES)
def model(request: pytest.FixtureRequest) -> Iterator[SegModel]:
    net = build(request.param)
    yield net


def images(batch: int, size: tuple[int, int], seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 3, *size, generator=gen)


def stage_aliases(model: SegModel) -> list[str]:
    return [a for a in model.layer_aliases() if STAGE.match(a)]


def test_every_factory_has_tiny_kwargs() -> None:
    for name in MODEL_NAMES:
        factory = MODELS.get(name)
        tiny = getattr(factory, "tiny_kwargs", None)
        files = getattr(factory, "tiny_files", None)
        expect(isinstance(tiny, dict) or callable(files), f"{name} has no tiny_kwargs dict")


def test_is_segmodel(model: SegModel) -> None:
    expect(isinstance(model, SegModel), "isinstance(model, SegModel)")
    expect(model.num_classes == NUM_CLASSES, "model.num_classes == NUM_CLASSES")


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("batch", [1, 2])
def test_logits_shape_and_finite(model: SegModel, batch: int, size: tuple[int, int]) -> None:
    model.eval()
    with torch.no_grad():
        logits = model(images(batch, size))
    expect(
        logits.shape == (batch, NUM_CLASSES, *size), "logits.shape == (batch, NUM_CLASSES, *size)"
    )
    expect(logits.dtype == torch.float32, "logits.dtype == torch.float32")
    expect(torch.isfinite(logits).all(), "torch.isfinite(logits).all()")
    # Random inputs should not give a constant map: the network actually ran.
    expect(logits.std() > 0, "logits.std() > 0")


def test_layer_names_have_stages_and_decoder(model: SegModel) -> None:
    require_taps(model)
    aliases = list(model.layer_aliases())
    stages = stage_aliases(model)
    expect(stages, f"no encoder.stageN alias in {aliases}")
    numbers = [int(STAGE.match(s).group(1)) for s in stages]  # type: ignore[union-attr]
    expect(numbers == list(range(1, len(stages) + 1)), "numbers == list(range(1, len(stages) + 1))")
    expect("decoder" in aliases, '"decoder" in aliases')
    names = model.layer_names()
    expect(names[: len(aliases)] == aliases, "names[: len(aliases)] == aliases")
    raw = [n for n, _ in model.named_modules() if n]
    expect(set(raw) <= set(names), "set(raw) <= set(names)")


def _count_calls(model: nn.Module) -> tuple[Counter[str], list[torch.utils.hooks.RemovableHandle]]:
    counts: Counter[str] = Counter()
    handles = []
    for name, module in model.named_modules():

        def hook(_m: nn.Module, _i: object, _o: object, _name: str = name) -> None:
            counts[_name] += 1

        handles.append(module.register_forward_hook(hook))
    return counts, handles


def test_forward_features_single_pass_same_logits(model: SegModel) -> None:
    require_taps(model)
    model.eval()
    x = images(2, (50, 70), seed=1)
    counts, handles = _count_calls(model)
    try:
        with torch.no_grad():
            reference = model(x)
        plain = Counter(counts)
        counts.clear()
        with torch.no_grad():
            logits, feats = model.forward_features(x, ["encoder.*", "decoder"])
        tapped = Counter(counts)
    finally:
        for handle in handles:
            handle.remove()
    expect(tapped[""] == 1, 'tapped[""] == 1')
    # One pass of the network: every direct child holding parameters runs exactly once ...
    for child_name, child in model.named_children():
        if any(True for _ in child.parameters()):
            expect(tapped[child_name] == 1, f"{child_name} ran {tapped[child_name]} times")
    # ... and nothing inside it is recomputed for the features.
    expect(tapped == plain, "forward_features ran modules a different number of times")
    expect(
        torch.allclose(logits, reference, atol=1e-5, rtol=1e-4),
        "torch.allclose(logits, reference, atol=1e-5, rtol=1e-4)",
    )
    expect(
        list(feats) == [*stage_aliases(model), "decoder"],
        'list(feats) == [*stage_aliases(model), "decoder"]',
    )
    for name, feat in feats.items():
        expect(feat.ndim == 4, f"{name}: {tuple(feat.shape)}")
        expect(feat.shape[0] == 2 and min(feat.shape[1:]) >= 1, f"{name}: {tuple(feat.shape)}")
        expect(torch.isfinite(feat).all(), "torch.isfinite(feat).all()")


def test_gradients_reach_input_and_parameters(model: SegModel) -> None:
    model.train()
    x = images(2, (32, 48), seed=2).requires_grad_(True)
    params = [p for p in model.parameters() if p.requires_grad]
    if getattr(MODELS.get(_entry_name(model)), "taps_layers", True):
        logits, feats = model.forward_features(x, ["encoder.*", "decoder"])
    else:
        logits, feats = model(x), {}
    labels = torch.randint(0, NUM_CLASSES, (2, 32, 48), generator=torch.Generator().manual_seed(0))
    loss = nn.functional.cross_entropy(logits, labels)
    (grad_x,) = torch.autograd.grad(loss, x, retain_graph=True)
    expect(grad_x.abs().sum() > 0, "grad_x.abs().sum() > 0")
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    expect(any(g is not None and g.abs().sum() > 0 for g in grads), "no gradient from the logits")
    for name, feat in feats.items():
        loss = feat.pow(2).mean()
        grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
        expect(any(g is not None and g.abs().sum() > 0 for g in grads), name)
    model.zero_grad(set_to_none=True)


@pytest.mark.parametrize("training", [True, False])
def test_forward_features_keeps_modes(model: SegModel, training: bool) -> None:
    require_taps(model)
    model.train(training)
    before = {name: m.training for name, m in model.named_modules()}
    flags = {name: p.requires_grad for name, p in model.named_parameters()}
    model.forward_features(images(2, (64, 64)), ["encoder.stage1", "decoder"])
    expect(
        {name: m.training for name, m in model.named_modules()} == before,
        "{name: m.training for name, m in model.named_modules()} == before",
    )
    expect(
        {name: p.requires_grad for name, p in model.named_parameters()} == flags,
        "{name: p.requires_grad for name, p in model.named_parameters()} == flags",
    )
    model.eval()


def test_resolve_layers(model: SegModel) -> None:
    require_taps(model)
    stages = stage_aliases(model)
    expect(
        model.resolve_layers("encoder.*") == stages, 'model.resolve_layers("encoder.*") == stages'
    )
    expect(
        model.resolve_layers(["decoder", "encoder.stage1"]) == ["decoder", "encoder.stage1"],
        'model.resolve_layers(["decoder", "encoder.stage1"]) == ["decoder", "encoder.stage1"]',
    )
    expect(
        model.resolve_layers(["encoder.stage1", "encoder.stage*"]) == stages,
        'model.resolve_layers(["encoder.stage1", "encoder.stage*"]) == stages',
    )
    raw = next(n for n, _ in model.named_modules() if n)
    expect(model.resolve_layers(raw) == [raw], "model.resolve_layers(raw) == [raw]")
    with pytest.raises(ConfigError, match=r"Unknown layer 'encoder\.stage99'") as info:
        model.resolve_layers(["encoder.stage99"])
    expect(
        info.value.hint is not None and "encoder.stage1" in info.value.hint,
        'info.value.hint is not None and "encoder.stage1" in info.value.hint',
    )
    with pytest.raises(ConfigError, match="no_such_layer"):
        model.resolve_layers("no_such_layer*")


@pytest.mark.parametrize(
    "bad",
    [
        pytest.param(lambda: torch.full((1, 3, 32, 32), 1.5), id="above-1"),
        pytest.param(lambda: torch.full((1, 3, 32, 32), -0.2), id="below-0"),
        pytest.param(lambda: torch.rand(1, 1, 32, 32), id="one-channel"),
        pytest.param(lambda: torch.rand(3, 32, 32), id="no-batch"),
        pytest.param(
            lambda: torch.rand(1, 3, 32, 32).index_fill_(2, torch.tensor([3]), float("nan")),
            id="nan",
        ),
        pytest.param(lambda: torch.randint(0, 255, (1, 3, 32, 32), dtype=torch.uint8), id="uint8"),
    ],
)
def test_rejects_bad_inputs(model: SegModel, bad: object) -> None:
    x = bad()  # type: ignore[operator]
    with pytest.raises(ConfigError, match="images"):
        model(x)
    taps = getattr(MODELS.get(_entry_name(model)), "taps_layers", True)
    with pytest.raises(ConfigError, match="images"):
        model.forward_features(x, ["decoder"] if taps else [])


@pytest.mark.parametrize("name", MODEL_NAMES)
@pytest.mark.parametrize("num_classes", [0, -1, 2.5, True])
def test_rejects_bad_num_classes(name: str, num_classes: object) -> None:
    kwargs = tiny_args(name)
    with pytest.raises(ConfigError, match="num_classes"):
        MODELS.create(name, **kwargs, num_classes=num_classes)
