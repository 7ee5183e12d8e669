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


def _table(model: Any) -> dict[str, dict[float, float]]:
    table: dict[str, dict[float, float]] = {"clean": {0.0: _miou(model, None)}}
    for name in ("fgsm", "pgd", "segpgd", "cospgd"):
        kwargs = {} if name == "fgsm" else {"steps": STEPS, "seed": 0}
        table[name] = {eps: _miou(model, ATTACKS.create(name, eps=eps, **kwargs)) for eps in EPS}
    return table


def _check(table: dict[str, dict[float, float]], *, family_tolerance: float) -> None:
    clean = table["clean"][0.0]
    assert clean > 0.6, f"the model did not learn (clean mIoU {clean:.3f})"
    for eps in EPS:
        assert table["pgd"][eps] <= table["fgsm"][eps], (eps, table)
        for name in ("segpgd", "cospgd"):
            assert table[name][eps] <= table["pgd"][eps] + family_tolerance, (name, eps, table)
    for name in ("pgd", "segpgd", "cospgd"):
        series = [clean] + [table[name][eps] for eps in EPS]
        assert all(b <= a for a, b in itertools.pairwise(series)), (name, series)
    assert table["pgd"][0.04] < clean - 0.2  # the attack really hurts


@pytest.mark.slow
def test_strength_on_trained_conv_net() -> None:
    """A TinyConvNet (the ``module`` entry's test configuration): every ordering strictly.

    Measured here (16 test images): clean 0.706; at eps 0.01 FGSM 0.482, PGD 0.449,
    SegPGD 0.419, CosPGD 0.411; at 0.04 FGSM 0.323, PGD 0.263, SegPGD 0.190, CosPGD 0.148.
    """
    _check(_table(_trained("module")), family_tolerance=0.0)


@pytest.mark.slow
def test_strength_on_trained_segformer() -> None:
    """SegFormer (tiny). Measured here (16 test images): clean 0.817; at eps 0.01 FGSM
    0.7598, PGD 0.7578, SegPGD 0.7577, CosPGD 0.7576; at 0.04 FGSM 0.622, PGD 0.581,
    SegPGD 0.570, CosPGD 0.563. SegPGD / CosPGD are not always stronger than PGD on this
    model: on 24 test images, at eps 0.005 PGD 0.8091 vs SegPGD 0.8108 and CosPGD 0.8105,
    at 0.02 PGD 0.7137 vs SegPGD 0.7141. Hence a tolerance of 0.005 mIoU for that
    comparison (the others are strict)."""
    _check(_table(_trained("segformer")), family_tolerance=0.005)
