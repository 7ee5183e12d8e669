"""The attack contract, checked for every entry of ``ATTACKS`` (plugin attacks included)."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from attack_helpers import HEIGHT, NUM_CLASSES, WIDTH, create_attack, make_batch, make_tiny

from robustseg import ATTACKS, MODELS
from robustseg.errors import ConfigError

NAMES = ATTACKS.list()
TOL = 1e-6


def _norm(attack: Any) -> str:
    return getattr(attack, "norm", "linf")


def _distance(adv: torch.Tensor, images: torch.Tensor, norm: str) -> torch.Tensor:
    delta = (adv - images).flatten(1)
    return delta.abs().amax(dim=1) if norm == "linf" else delta.norm(p=2, dim=1)


def _check_output(attack: Any, adv: torch.Tensor, images: torch.Tensor) -> None:
    assert isinstance(adv, torch.Tensor)
    assert adv.shape == images.shape and adv.dtype == images.dtype
    assert not adv.requires_grad
    assert float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0
    assert float(_distance(adv, images, _norm(attack)).max()) <= attack.eps + TOL


def test_builtins_registered() -> None:
    for name in ("fgsm", "pgd", "bim", "segpgd", "cospgd"):
        assert name in NAMES
    assert ATTACKS.get("pgd").__module__ == "robustseg.attacks.pgd"


@pytest.mark.parametrize("name", NAMES)
def test_output_in_range_and_ball(name: str, tiny: torch.nn.Module, batch: Any) -> None:
    images, labels = batch
    attack = create_attack(name, eps=0.03)
    adv = attack(tiny, images, labels)
    _check_output(attack, adv, images)
    # The attack does something: some pixel moved.
    assert float((adv - images).abs().max()) > 0.0


@pytest.mark.parametrize("name", NAMES)
def test_eps_zero_returns_input(name: str, tiny: torch.nn.Module, batch: Any) -> None:
    images, labels = batch
    adv = create_attack(name, eps=0.0)(tiny, images, labels)
    assert torch.equal(adv, images)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("training", [False, True], ids=["eval", "train"])
def test_model_state_restored(name: str, training: bool, batch: Any) -> None:
    images, labels = batch
    model = make_tiny().train(training)
    model.bn.eval()  # a mixed-mode model stays mixed
    model.conv1.bias.requires_grad_(False)  # a frozen parameter stays frozen
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    modes = {n: m.training for n, m in model.named_modules()}
    adv = create_attack(name, eps=0.03)(model, images, labels)
    _check_output(create_attack(name, eps=0.03), adv, images)
    assert {n: p.requires_grad for n, p in model.named_parameters()} == flags
    assert {n: m.training for n, m in model.named_modules()} == modes
    assert all(p.grad is None for p in model.parameters())
    assert model.check_inputs


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_output(name: str, tiny: torch.nn.Module, batch: Any) -> None:
    images, labels = batch
    first = create_attack(name, eps=0.03, seed=3)(tiny, images, labels)
    torch.rand(5)  # the global RNG state does not matter
    second = create_attack(name, eps=0.03, seed=3)(tiny, images, labels)
    assert torch.equal(first, second)
    attack = create_attack(name, eps=0.03, seed=3)
    assert torch.equal(attack(tiny, images, labels), attack(tiny, images, labels))


@pytest.mark.parametrize("name", NAMES)
def test_batch_of_one_odd_size(name: str, tiny: torch.nn.Module) -> None:
    images, labels = make_batch(1, seed=4, height=HEIGHT - 3, width=WIDTH + 5)
    attack = create_attack(name, eps=0.02)
    adv = attack(tiny, images, labels)
    _check_output(attack, adv, images)


@pytest.mark.filterwarnings("ignore:TF32 acceleration on top of oneDNN")
@pytest.mark.parametrize("name", NAMES)
def test_sample_ids_independent_of_batch_mates(name: str, tiny: torch.nn.Module) -> None:
    """Attack [a, b] with ids [7, 8], [a] alone with id 7 and [b, a] with ids [8, 7]:
    a's adversarial image is the same. Both images have 16 ignored pixels, so the batch
    mean of the loss differs from a's own mean by an exact factor 2, and oneDNN (whose
    kernels round differently for other batch sizes) is off: any difference left would be
    coupling inside the attack."""
    images, labels = make_batch(2, seed=5)
    attack = create_attack(name, eps=0.03, seed=11)
    with torch.backends.mkldnn.flags(enabled=False):
        pair = attack(tiny, images, labels, sample_ids=[7, 8])
        alone = attack(tiny, images[:1], labels[:1], sample_ids=torch.tensor([7]))
        swapped = attack(tiny, images.flip(0), labels.flip(0), sample_ids=[8, 7])
    torch.testing.assert_close(pair[:1], alone, atol=1e-5, rtol=0)
    torch.testing.assert_close(pair, swapped.flip(0), atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", NAMES)
def test_describe_is_json(name: str) -> None:
    import json

    attack = create_attack(name, eps=0.02, seed=1)
    described = attack.describe()
    assert described["name"] == name == attack.name
    if "eps" not in getattr(ATTACKS.get(name), "fixed_parameters", {}):
        assert described["eps"] == 0.02
    json.dumps(described, allow_nan=False)


@pytest.mark.parametrize("name", NAMES)
def test_float64_images_attacked_in_float64(name: str, batch: Any) -> None:
    """float64 images, float32 model: the result is float64 and inside the ball measured
    in float64; a float64 model gets float64 images unchanged. (A raw torch dtype error
    before.)"""
    images, labels = batch
    images = images.double()
    attack = create_attack(name, eps=0.03)
    for model in (make_tiny(), make_tiny().double()):
        adv = attack(model, images, labels)
        _check_output(attack, adv, images)
        assert float((adv - images).abs().max()) > 0.0


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_images_refused(name: str, dtype: torch.dtype, batch: Any) -> None:
    images, labels = batch
    attack = create_attack(name, eps=0.03)
    with pytest.raises(ConfigError, match=rf"float32 or torch.float64.*but got {dtype}"):
        attack(make_tiny(), images.to(dtype), labels)


FAMILIES = ["segformer", "deeplabv3", "pspnet"]


@pytest.fixture(scope="module")
def family_models() -> dict[str, torch.nn.Module]:
    """Built-in model families, one tiny model each: a missing one fails (no skip)."""
    models = {}
    for family in FAMILIES:
        kwargs = dict(getattr(MODELS.get(family), "tiny_kwargs", {}))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            models[family] = MODELS.create(family, num_classes=NUM_CLASSES, **kwargs).eval()
    return models


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("name", NAMES)
def test_model_families(name: str, family: str, family_models: dict[str, Any]) -> None:
    model = family_models[family]
    images, labels = make_batch(2, seed=6, height=36, width=44)  # small, not divisible by 32
    attack = create_attack(name, eps=0.02)
    adv = attack(model, images, labels, sample_ids=[0, 1])
    _check_output(attack, adv, images)
    assert float((adv - images).abs().max()) > 0.0
    assert all(p.grad is None for p in model.parameters())
