"""The certifier contract, checked for every selected entry of ``CERTIFIERS``.

A certifier is created from its class's ``tiny_kwargs`` dict (small sample counts; none:
its defaults) and called as ``certifier(model, images, radius=[...], sample_ids=...,
seed=...)`` on a tiny conv model (3 classes, 40x56 images, eval mode). It returns a
:class:`~robustseg.certify.CertifiedResult` of the radii asked for: LongTensor predictions
``[R, B, H, W]`` holding classes or ``ABSTAIN``, p-values of that shape, ``majority`` and
``counts`` ``[B, H, W]``; a certificate at a larger radius certifies no pixel a smaller one
abstains on; an image's certificate does not depend on its batch-mates (its ``sample_ids``
seed it); a model that ignores its input is certified everywhere at radius 0; the model's
mode and input checks are as they were; a model in train mode is a ``ConfigError``;
``describe()`` is JSON naming the certifier and every ``__init__`` argument.
"""

from __future__ import annotations

import inspect
import json
from typing import Any

import pytest
import torch

from robustseg.certify.base import ABSTAIN, Certifier
from robustseg.certify.result import CertifiedResult
from robustseg.errors import ConfigError
from robustseg.metrics import predicted_labels
from robustseg.models.base import SegModel
from robustseg.registry import CERTIFIERS
from robustseg.testing.expect import expect
from robustseg.testing.selection import contract_names
from robustseg.testing.tiny import HEIGHT, NUM_CLASSES, WIDTH, make_batch, make_tiny

__all__ = [
    "CERTIFIER_NAMES",
    "make_certifier",
    "test_certifier_certifies_a_constant_model_everywhere",
    "test_certifier_describe_names_every_argument",
    "test_certifier_ignores_batch_mates",
    "test_certifier_refuses_a_model_in_train_mode",
    "test_certifier_result_contract",
]

CERTIFIER_NAMES = contract_names("certifiers")
RADII = [0.0, 0.05]


def make_certifier(name: str) -> Certifier:
    """The entry created from its class's ``tiny_kwargs`` (its defaults without)."""
    kwargs: dict[str, Any] = dict(getattr(CERTIFIERS.get(name), "tiny_kwargs", {}))
    certifier: Certifier = CERTIFIERS.create(name, **kwargs)
    return certifier


class _Constant(SegModel):
    """Ignores its input: class ``row % 3`` everywhere."""

    def __init__(self) -> None:
        super().__init__(NUM_CLASSES)

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        rows = torch.arange(x_normalized.shape[-2], device=x_normalized.device) % NUM_CLASSES
        logits = torch.nn.functional.one_hot(rows, NUM_CLASSES).T.float()[:, :, None]
        return logits.expand(x_normalized.shape[0], -1, -1, x_normalized.shape[-1]) + 0.0


@pytest.mark.parametrize("name", CERTIFIER_NAMES)
def test_certifier_result_contract(name: str) -> None:
    model = make_tiny(seed=0)
    images, _ = make_batch(2, seed=0)
    result = make_certifier(name)(model, images, radius=RADII, sample_ids=[5, 6], seed=0)
    expect(isinstance(result, CertifiedResult), f"'{name}' returned {type(result).__name__}")
    expect(result.radii == tuple(RADII), f"'{name}' returned radii {result.radii}")
    shape = (len(RADII), 2, HEIGHT, WIDTH)
    expect(tuple(result.predictions.shape) == shape, f"'{name}' predictions not {shape}")
    expect(result.predictions.dtype == torch.int64, f"'{name}' predictions not int64")
    expect(tuple(result.pvalues.shape) == shape, f"'{name}' p-values not {shape}")
    for what in ("majority", "counts"):
        got = tuple(getattr(result, what).shape)
        expect(got == shape[1:], f"'{name}' {what} of shape {got}")
    values = set(result.predictions.unique().tolist())
    expect(values <= {*range(NUM_CLASSES), ABSTAIN}, f"'{name}' predicted {sorted(values)}")
    larger = result.predictions[1] != ABSTAIN
    expect(
        not bool((larger & (result.predictions[0] == ABSTAIN)).any()),
        f"'{name}' certifies at radius {RADII[1]} a pixel it abstains on at {RADII[0]}",
    )
    expect(not model.training and model.check_inputs, f"'{name}' changed the model's state")


@pytest.mark.parametrize("name", CERTIFIER_NAMES)
def test_certifier_ignores_batch_mates(name: str) -> None:
    model, certifier = make_tiny(seed=0), make_certifier(name)
    images, _ = make_batch(3, seed=1)
    whole = certifier(model, images, radius=RADII, sample_ids=[3, 4, 5], seed=2)
    alone = certifier(model, images[1:2], radius=RADII, sample_ids=[4], seed=2)
    expect(
        torch.equal(alone.predictions[:, 0], whole.predictions[:, 1]),
        f"'{name}' certifies an image differently with other images in its batch",
    )


@pytest.mark.parametrize("name", CERTIFIER_NAMES)
def test_certifier_certifies_a_constant_model_everywhere(name: str) -> None:
    images, _ = make_batch(1, seed=2)
    model = _Constant().eval()
    result = make_certifier(name)(model, images, radius=0.0, sample_ids=[0])
    with torch.no_grad():
        expected = predicted_labels(model(images))
    expect(
        torch.equal(result.prediction, expected),
        f"'{name}' does not certify every pixel of a model that ignores its input",
    )


@pytest.mark.parametrize("name", CERTIFIER_NAMES)
def test_certifier_refuses_a_model_in_train_mode(name: str) -> None:
    images, _ = make_batch(1, seed=3)
    with pytest.raises(ConfigError):
        make_certifier(name)(make_tiny().train(), images, radius=0.0)


@pytest.mark.parametrize("name", CERTIFIER_NAMES)
def test_certifier_describe_names_every_argument(name: str) -> None:
    certifier = make_certifier(name)
    described = certifier.describe()
    expect(described.get("name") == name, f"describe() of '{name}' names {described.get('name')}")
    arguments = [a for a in inspect.signature(type(certifier).__init__).parameters if a != "self"]
    missing = [a for a in arguments if a not in described]
    expect(not missing, f"describe() of '{name}' lacks {missing}")
    json.dumps(described, allow_nan=False)
