"""Attack strength on trained, undefended models (synthetic-indoor free space).

The models are trained briefly with the engine until they are clearly better than chance,
then evaluated (dataset-level mIoU, the engine's evaluate) under each attack:
PGD <= FGSM at the same eps, mIoU non-increasing in eps, and SegPGD / CosPGD at least as
strong as PGD on the same budget (same eps, steps, alpha and random start).
"""

from __future__ import annotations

import functools
import itertools
from typing import Any

import pytest
import torch

from robustseg import ATTACKS, DATASETS, DEFENSES, MODELS, engine

EPS = (0.01, 0.02, 0.04)
STEPS = 10
IMAGE_SIZE = 48


@functools.cache
def _data() -> tuple[Any, Any]:
    train_set = DATASETS.create(
        "synthetic-indoor", split="train", image_size=IMAGE_SIZE, num_items=64
    )
    test_set = DATASETS.create(
        "synthetic-indoor", split="test", image_size=IMAGE_SIZE, num_items=16
    )
    return train_set, test_set


@functools.cache
def _trained(name: str) -> Any:
    train_set, _ = _data()
    kwargs = dict(getattr(MODELS.get(name), "tiny_kwargs", {}))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = MODELS.create(name, num_classes=train_set.num_classes, **kwargs)
    config = engine.TrainConfig(
        epochs=8, batch_size=8, lr=0.05, patience=None, progress=False, device="cpu"
    )
    engine.train(model, DEFENSES.create("none"), train_set, config=config)
    return model.eval()


def _miou(model: Any, attack: Any) -> float:
    _, test_set = _data()
    return float(engine.evaluate(model, test_set, attack=attack, batch_size=8, device="cpu").miou)


def _table(model: Any, hurt_eps: float) -> dict[str, dict[float, float]]:
    table: dict[str, dict[float, float]] = {"clean": {0.0: _miou(model, None)}}
    for name in ("fgsm", "pgd", "segpgd", "cospgd"):
        kwargs = {} if name == "fgsm" else {"steps": STEPS, "seed": 0}
        table[name] = {eps: _miou(model, ATTACKS.create(name, eps=eps, **kwargs)) for eps in EPS}
    if hurt_eps not in EPS:
        attack = ATTACKS.create("pgd", eps=hurt_eps, steps=STEPS, seed=0)
        table["pgd"][hurt_eps] = _miou(model, attack)
    return table


def _check(
    table: dict[str, dict[float, float]], *, family_tolerance: float, hurt_eps: float
) -> None:
    clean = table["clean"][0.0]
    assert clean > 0.6, f"the model did not learn (clean mIoU {clean:.3f})"
    for eps in EPS:
        assert table["pgd"][eps] <= table["fgsm"][eps], (eps, table)
        for name in ("segpgd", "cospgd"):
            assert table[name][eps] <= table["pgd"][eps] + family_tolerance, (name, eps, table)
    for name in ("pgd", "segpgd", "cospgd"):
        series = [clean] + [table[name][eps] for eps in sorted(table[name])]
        assert all(b <= a for a, b in itertools.pairwise(series)), (name, series)
    assert table["pgd"][hurt_eps] < clean - 0.2, table  # the attack really hurts


@pytest.mark.slow
def test_strength_on_trained_conv_net() -> None:
    """A TinyConvNet (the ``module`` entry's test configuration): every ordering strictly.

    Measured here (16 test images): clean 0.706; at eps 0.01 FGSM 0.482, PGD 0.449,
    SegPGD 0.419, CosPGD 0.411; at 0.04 FGSM 0.323, PGD 0.263, SegPGD 0.190, CosPGD 0.148.
    """
    _check(_table(_trained("module"), 0.04), family_tolerance=0.0, hurt_eps=0.04)


@pytest.mark.slow
def test_strength_on_trained_segformer() -> None:
    """SegFormer (tiny). SegPGD / CosPGD are not always stronger than PGD on this model
    (at small eps they can trail it by a few thousandths of mIoU on some test images), hence
    a tolerance of 0.005 mIoU for that comparison; the other orderings are strict."""
    # A transformer trained this briefly is smoother than the conv net: whether PGD-10 at
    # eps 0.04 already removes 0.2 mIoU depends on the training's data order (it did for
    # one seed stream and not for another), so the "really hurts" check is made at eps 0.08.
    _check(_table(_trained("segformer"), 0.08), family_tolerance=0.005, hurt_eps=0.08)
