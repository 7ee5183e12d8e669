"""The attack contract, checked for every selected entry of ``ATTACKS``.

An attack returns images in [0, 1] inside the eps ball of its ``norm`` (``eps = 0`` gives
the input back), float64 images are attacked in float64 and half precision is refused,
the model's train/eval modes and ``requires_grad`` flags are left as they were and no
parameter gradient is written, the same seed gives the same output, a batch of one with
an odd image size works, ``sample_ids`` make an image's result independent of its
batch-mates, ``describe()`` is JSON with ``name`` and ``eps``, and every built-in model
family can be attacked. Attacks are created with ``steps=3`` where they take ``steps``;
a fitted attack (:class:`~robustseg.attacks.fitted.FittedAttack`) is fitted first.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
from typing import Any

import pytest
import torch

from robustseg import ATTACKS, MODELS
from robustseg.attacks.fitted import FittedAttack
from robustseg.attacks.traits import declared
from robustseg.errors import ConfigError
from robustseg.testing.expect import expect
from robustseg.testing.selection import contract_names
from robustseg.testing.tiny import HEIGHT, NUM_CLASSES, WIDTH, TinySeg, make_batch, make_tiny

__all__ = [
    "NAMES",
    "batch",
    "create_attack",
    "family_models",
    "requires",
    "test_batch_of_one_odd_size",
    "test_describe_is_json",
    "test_eps_zero_returns_input",
    "test_float64_images_attacked_in_float64",
    "test_half_precision_images_refused",
    "test_model_families",
    "test_model_state_restored",
    "test_output_in_range_and_ball",
    "test_same_seed_same_output",
    "test_sample_ids_independent_of_batch_mates",
    "tiny",
]


def _require(module: str, install: str) -> None:
    """Skip without ``module`` on a developer machine; fail under CI (``CI`` set), where
    every optional dependency is installed, so a missing one never turns into a skip."""
    if importlib.util.find_spec(module) is None:
        if os.environ.get("CI"):
            raise RuntimeError(f"{module} is not installed, but CI is set ({install})")
        pytest.skip(f"{module} is not installed ({install})")


def requires(name: str) -> None:
    """The optional module the attack declares it needs (``requires``: torchattacks for
    ``ta:*`` entries, adv-lib for ``advlib:*`` ones)."""
    module = declared(name, "requires")
    if module is not None:
        _require(module, f"the attack '{name}' needs it: see docs/install.md")


def create_attack(name: str, **kwargs: Any) -> Any:
    """``ATTACKS.create(name, **kwargs)`` with few iterations: 3 ``steps`` where the attack
    takes them, 10 of another declared ``iteration_argument``.

    A :class:`~robustseg.attacks.fitted.FittedAttack` (``universal``, ``patch``) comes
    back fitted, on two training images of :func:`make_tiny` (other images than any test
    batch), so the contract checks apply it like any attack. An attack that fixes ``eps``
    (``patch``: no eps ball, ``eps = 1``) is created without the ``eps`` asked for, and a
    check that needs ``eps = 0`` is skipped for it.
    """
    requires(name)
    argument = declared(name, "iteration_argument")
    if argument is not None and argument != "steps":  # e.g. a gradient-free attack's queries
        kwargs = {argument: 10, **kwargs}
    fixes_eps = "eps" in getattr(ATTACKS.get(name), "fixed_parameters", {})
    if fixes_eps and kwargs.pop("eps", None) == 0.0:
        pytest.skip(f"'{name}' fixes eps (it has no eps ball to shrink to zero)")
    try:
        attack = ATTACKS.create(name, steps=3, **kwargs)
    except ConfigError as exc:
        if "steps" not in exc.message:
            raise
        attack = ATTACKS.create(name, **kwargs)
    if isinstance(attack, FittedAttack):
        attack.fit(make_tiny(), [make_batch(2, seed=99)])
    return attack


@pytest.fixture
def tiny() -> TinySeg:
    """A fresh tiny conv SegModel in eval mode."""
    return make_tiny()


@pytest.fixture
def batch() -> tuple[torch.Tensor, torch.Tensor]:
    """Two 40x56 images and labels with ignored pixels."""
    return make_batch()


NAMES = contract_names("attacks")
TOL = 1e-6


def _who(attack: Any) -> str:
    return repr(getattr(attack, "name", type(attack).__name__))


def _norm(attack: Any) -> str:
    return getattr(attack, "norm", "linf")


def _distance(adv: torch.Tensor, images: torch.Tensor, norm: str) -> torch.Tensor:
    delta = (adv - images).flatten(1)
    return delta.abs().amax(dim=1) if norm == "linf" else delta.norm(p=2, dim=1)


def _check_output(attack: Any, adv: torch.Tensor, images: torch.Tensor) -> None:
    expect(
        isinstance(adv, torch.Tensor),
        f"{_who(attack)} returned a {type(adv).__name__}, not a tensor",
    )
    expect(
        adv.shape == images.shape and adv.dtype == images.dtype,
        f"{_who(attack)}: adv.shape == images.shape and adv.dtype == images.dtype",
    )
    expect(not adv.requires_grad, f"{_who(attack)} returned images that require grad")
    expect(
        float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0,
        f"{_who(attack)}: float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0",
    )
    expect(
        float(_distance(adv, images, _norm(attack)).max()) <= attack.eps + TOL,
        f"{_who(attack)}: float(_distance(adv, images, _norm(attack)).max()) <= attack.eps + TOL",
    )


@pytest.mark.parametrize("name", NAMES)
def test_output_in_range_and_ball(name: str, tiny: torch.nn.Module, batch: Any) -> None:
    images, labels = batch
    attack = create_attack(name, eps=0.03)
    adv = attack(tiny, images, labels)
    _check_output(attack, adv, images)
    # The attack does something: some pixel moved.
    expect(
        float((adv - images).abs().max()) > 0.0,
        f"'{name}': float((adv - images).abs().max()) > 0.0",
    )


@pytest.mark.parametrize("name", NAMES)
def test_eps_zero_returns_input(name: str, tiny: torch.nn.Module, batch: Any) -> None:
    images, labels = batch
    adv = create_attack(name, eps=0.0)(tiny, images, labels)
    expect(torch.equal(adv, images), f"'{name}' with eps=0 changed the images")


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("training", [False, True], ids=["eval", "train"])
def test_model_state_restored(name: str, training: bool, batch: Any) -> None:
    images, labels = batch
    model = make_tiny().train(training)
    model.bn.eval()  # a mixed-mode model stays mixed
    model.get_parameter("conv1.bias").requires_grad_(False)  # a frozen parameter stays frozen
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    modes = {n: m.training for n, m in model.named_modules()}
    adv = create_attack(name, eps=0.03)(model, images, labels)
    _check_output(create_attack(name, eps=0.03), adv, images)
    expect(
        {n: p.requires_grad for n, p in model.named_parameters()} == flags,
        f"'{name}': {{n: p.requires_grad for n, p in model.named_parameters()}} == flags",
    )
    expect(
        {n: m.training for n, m in model.named_modules()} == modes,
        f"'{name}': {{n: m.training for n, m in model.named_modules()}} == modes",
    )
    expect(
        all(p.grad is None for p in model.parameters()),
        f"'{name}': all(p.grad is None for p in model.parameters())",
    )
    expect(model.check_inputs, f"'{name}' turned the model's input checks off")


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_output(name: str, tiny: torch.nn.Module, batch: Any) -> None:
    images, labels = batch
    first = create_attack(name, eps=0.03, seed=3)(tiny, images, labels)
    torch.rand(5)  # the global RNG state does not matter
    second = create_attack(name, eps=0.03, seed=3)(tiny, images, labels)
    expect(torch.equal(first, second), f"'{name}' with one seed gave two outputs")
    attack = create_attack(name, eps=0.03, seed=3)
    expect(
        torch.equal(attack(tiny, images, labels), attack(tiny, images, labels)),
        f"'{name}': torch.equal(attack(tiny, images, labels), attack(tiny, images, labels))",
    )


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
    attack = create_attack(name, eps=0.02, seed=1)
    described = attack.describe()
    expect(
        described["name"] == name == attack.name,
        f"'{name}': described[\"name\"] == name == attack.name",
    )
    if "eps" not in getattr(ATTACKS.get(name), "fixed_parameters", {}):
        expect(described["eps"] == 0.02, f"'{name}'.describe()['eps'] is not the eps given")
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
        expect(
            float((adv - images).abs().max()) > 0.0,
            f"'{name}': float((adv - images).abs().max()) > 0.0",
        )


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
    expect(
        float((adv - images).abs().max()) > 0.0,
        f"'{name}': float((adv - images).abs().max()) > 0.0",
    )
    expect(
        all(p.grad is None for p in model.parameters()),
        f"'{name}': all(p.grad is None for p in model.parameters())",
    )
