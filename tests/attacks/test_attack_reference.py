"""Reference checks: native ``pgd`` and ``fgsm`` equal torchattacks' PGD and FGSM.

How the same random start is injected: robustseg's ``pgd(seed=s)`` (without sample_ids)
draws its start from ``torch.Generator().manual_seed(s)``, and torchattacks draws from the
global generator, so ``torch.manual_seed(s)`` right before torchattacks' call gives both
the same start. ``random_start=False`` on both sides is checked as well. Labels 255 are
given to torchattacks as -100, its CrossEntropyLoss ignore value.
"""

from __future__ import annotations

import functools
from typing import Any

import pytest
import torch
from attack_helpers import NUM_CLASSES, make_batch, make_tiny, require_torchattacks

from robustseg import ATTACKS, MODELS

torchattacks = require_torchattacks()

ATOL = 1e-6


def _ta_labels(labels: torch.Tensor) -> torch.Tensor:
    return labels.masked_fill(labels == 255, -100)


@functools.cache
def _model(name: str) -> Any:
    if name == "tiny-conv":
        return make_tiny(seed=1)
    kwargs = dict(getattr(MODELS.get(name), "tiny_kwargs", {}))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(2)
        return MODELS.create(name, num_classes=NUM_CLASSES, **kwargs).eval()


MODEL_NAMES = ["tiny-conv", "segformer", "deeplabv3"]


@pytest.mark.parametrize("model_name", MODEL_NAMES)
@pytest.mark.parametrize("random_start", [True, False], ids=["random-start", "no-start"])
def test_pgd_equals_torchattacks(model_name: str, random_start: bool) -> None:
    model = _model(model_name)
    seed = 123
    images, labels = make_batch(2, seed=seed)
    ours = ATTACKS.create(
        "pgd", eps=0.03, alpha=0.01, steps=4, random_start=random_start, seed=seed
    )(model, images, labels)
    torch.manual_seed(seed)
    ref = torchattacks.PGD(model, eps=0.03, alpha=0.01, steps=4, random_start=random_start)(
        images, _ta_labels(labels)
    )
    torch.testing.assert_close(ours, ref, atol=ATOL, rtol=0)
    # ... and the adapter entry gives the same again.
    adapted = ATTACKS.create(
        "ta:PGD", eps=0.03, alpha=0.01, steps=4, random_start=random_start, seed=seed
    )(model, images, labels)
    torch.testing.assert_close(adapted, ref, atol=ATOL, rtol=0)


@pytest.mark.parametrize("seed", [0, 1, 2**40 + 7])
def test_pgd_equals_torchattacks_over_seeds(seed: int) -> None:
    model = _model("tiny-conv")
    images, labels = make_batch(3, seed=seed % 1000)
    ours = ATTACKS.create("pgd", eps=0.02, steps=3, seed=seed)(model, images, labels)
    torch.manual_seed(seed)
    ref = torchattacks.PGD(model, eps=0.02, alpha=2.5 * 0.02 / 3, steps=3)(
        images, _ta_labels(labels)
    )
    torch.testing.assert_close(ours, ref, atol=ATOL, rtol=0)


@pytest.mark.parametrize("model_name", MODEL_NAMES)
def test_fgsm_equals_torchattacks(model_name: str) -> None:
    model = _model(model_name)
    images, labels = make_batch(3, seed=8)
    ours = ATTACKS.create("fgsm", eps=0.02)(model, images, labels)
    ref = torchattacks.FGSM(model, eps=0.02)(images, _ta_labels(labels))
    torch.testing.assert_close(ours, ref, atol=ATOL, rtol=0)


def test_pgd_l2_equals_torchattacks_pgdl2() -> None:
    model = make_tiny(seed=3)
    images, labels = make_batch(2, seed=9)
    ours = ATTACKS.create("pgd", norm="l2", eps=0.5, alpha=0.1, steps=4, seed=5)(
        model, images, labels
    )
    torch.manual_seed(5)
    ref = torchattacks.PGDL2(model, eps=0.5, alpha=0.1, steps=4)(images, _ta_labels(labels))
    torch.testing.assert_close(ours, ref, atol=ATOL, rtol=0)


def test_targeted_pgd_equals_torchattacks_targeted_by_label() -> None:
    model = make_tiny(seed=4)
    images, labels = make_batch(2, seed=10)
    target = torch.full_like(labels, 255)
    target[:, 10:30, 10:40] = 2
    ours = ATTACKS.create("pgd", eps=0.03, alpha=0.01, steps=4, targeted=True, seed=1)(
        model, images, labels, target_mask=target
    )
    attack = torchattacks.PGD(model, eps=0.03, alpha=0.01, steps=4)
    attack.set_mode_targeted_by_label(quiet=True)
    torch.manual_seed(1)
    ref = attack(images, _ta_labels(target))
    torch.testing.assert_close(ours, ref, atol=ATOL, rtol=0)
