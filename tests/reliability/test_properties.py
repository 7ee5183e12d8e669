"""Property-based tests (hypothesis) of the attack invariants and the metrics.

Attacks: the adversarial image stays in the eps-ball of the clean one (L-inf or L2) and in
[0, 1], keeps shape and dtype (float32 or float64 images), and is a pure function of
(seed, sample ids). Metrics: the mIoU equals an independent numpy reference, is invariant
to a permutation of the class ids, and ignores ``ignore_index`` pixels whatever is predicted there.

Examples are derandomised (the same examples on every run), so CI is reproducible.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from robustseg import ATTACKS
from robustseg.metrics import (
    confusion_matrix,
    mean_iou,
    per_image_confusion,
    per_image_miou,
    scores_from_confusion,
)

IGNORE = 255
FAST = settings(max_examples=25, deadline=None, derandomize=True)
SLOW = settings(max_examples=30, deadline=None, derandomize=True)
ATTACK_NORMS = {"fgsm": ["linf"], "bim": ["linf"], "pgd": ["linf", "l2"], "segpgd": ["linf"]}
ATTACK_NORMS["cospgd"] = ["linf"]


def _model(classes: int) -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.Tanh(), nn.Conv2d(8, classes, 1))


@st.composite
def attack_cases(draw: st.DrawFn) -> tuple[str, str, float, int, torch.Tensor, torch.Tensor]:
    name = draw(st.sampled_from(sorted(ATTACK_NORMS)))
    norm = draw(st.sampled_from(ATTACK_NORMS[name]))
    eps = draw(st.floats(0.0, 0.3) if norm == "linf" else st.floats(0.0, 3.0))
    batch, side, classes = draw(st.integers(1, 2)), draw(st.integers(4, 12)), 3
    seed = draw(st.integers(0, 2**16))
    gen = torch.Generator().manual_seed(seed)
    images = torch.rand(batch, 3, side, side, generator=gen)
    # Saturated pixels test the [0, 1] clipping.
    images = torch.where(images > 0.9, torch.ones_like(images), images)
    images = torch.where(images < 0.1, torch.zeros_like(images), images)
    labels = torch.randint(0, classes, (batch, side, side), generator=gen)
    labels[torch.rand(labels.shape, generator=gen) < 0.2] = IGNORE
    images = images.to(draw(st.sampled_from([torch.float32, torch.float64])))
    return name, norm, eps, seed, images, labels


@SLOW
@given(attack_cases(), st.integers(1, 3))
def test_attack_stays_in_ball_and_range_and_is_deterministic(case, steps: int) -> None:
    name, norm, eps, seed, images, labels = case
    kwargs = {"eps": eps, "norm": norm, "seed": seed}
    if name != "fgsm":
        kwargs["steps"] = steps
    model = _model(3)
    ids = list(range(10, 10 + images.shape[0]))
    adv = ATTACKS.create(name, **kwargs)(model, images, labels, sample_ids=ids)
    assert adv.shape == images.shape and adv.dtype == images.dtype
    assert float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0
    delta = (adv - images).flatten(1)
    if norm == "linf":
        assert float(delta.abs().max()) <= eps + 1e-6
    else:
        assert float(delta.norm(dim=1).max()) <= eps * (1 + 1e-5) + 1e-6
    again = ATTACKS.create(name, **kwargs)(model, images.clone(), labels.clone(), sample_ids=ids)
    assert torch.equal(adv, again)
    # Per-image seeding: image i's result does not depend on the batch it is in. Up to
    # rounding: a forward in another batch size rounds differently (by processor), and a sign
    # step can turn that into another step at a pixel; another start would move them all.
    if images.shape[0] == 2:
        alone = ATTACKS.create(name, **kwargs)(model, images[1:], labels[1:], sample_ids=ids[1:])
        assert float((alone - adv[1:]).abs().mean()) <= 0.05 * eps + 1e-7


def _reference_miou(pred: np.ndarray, target: np.ndarray, classes: int) -> float:
    """mIoU by counting pixels with numpy, class by class (no confusion matrix)."""
    valid = target != IGNORE
    ious = []
    for c in range(classes):
        p, t = (pred == c) & valid, (target == c) & valid
        union = np.logical_or(p, t).sum()
        if union:
            ious.append(np.logical_and(p, t).sum() / union)
    return float(np.mean(ious)) if ious else math.nan


@st.composite
def segmentations(draw: st.DrawFn) -> tuple[torch.Tensor, torch.Tensor, int]:
    classes = draw(st.integers(1, 6))
    batch, height, width = draw(st.integers(1, 3)), draw(st.integers(1, 9)), draw(st.integers(1, 9))
    seed = draw(st.integers(0, 2**16))
    ignore_rate = draw(st.sampled_from([0.0, 0.3, 1.0]))
    gen = torch.Generator().manual_seed(seed)
    pred = torch.randint(0, classes, (batch, height, width), generator=gen)
    target = torch.randint(0, classes, (batch, height, width), generator=gen)
    target[torch.rand(target.shape, generator=gen) < ignore_rate] = IGNORE
    return pred, target, classes


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or abs(a - b) < 1e-9


@FAST
@given(segmentations())
def test_miou_matches_an_independent_reference(case) -> None:
    pred, target, classes = case
    matrix = confusion_matrix(pred, target, classes, IGNORE)
    assert int(matrix.sum()) == int((target != IGNORE).sum())
    expected = _reference_miou(pred.numpy(), target.numpy(), classes)
    assert _same(float(mean_iou(matrix)), expected)
    scores = scores_from_confusion(matrix, [str(c) for c in range(classes)], None)
    assert _same(scores.miou, expected)
    # Dataset-level: the sum of per-image matrices, not the mean of per-image mIoUs.
    per_image = per_image_confusion(pred, target, classes, IGNORE)
    assert torch.equal(per_image.sum(0), matrix)
    for i in range(pred.shape[0]):
        one = _reference_miou(pred[i].numpy(), target[i].numpy(), classes)
        assert _same(float(per_image_miou(per_image)[i]), one)


@FAST
@given(segmentations(), st.randoms(use_true_random=False))
def test_miou_is_invariant_to_class_permutation(case, rnd) -> None:
    pred, target, classes = case
    order = list(range(classes))
    rnd.shuffle(order)
    perm = torch.tensor(order)
    permuted_target = torch.where(target == IGNORE, target, perm[target.clamp(max=classes - 1)])
    before = float(mean_iou(confusion_matrix(pred, target, classes, IGNORE)))
    after = float(mean_iou(confusion_matrix(perm[pred], permuted_target, classes, IGNORE)))
    assert _same(before, after)


@FAST
@given(segmentations(), st.integers(0, 2**16))
def test_ignored_pixels_never_count(case, seed: int) -> None:
    pred, target, classes = case
    gen = torch.Generator().manual_seed(seed)
    other = torch.randint(0, classes, pred.shape, generator=gen)
    changed = torch.where(target == IGNORE, other, pred)  # differs only where ignored
    a = per_image_confusion(pred, target, classes, IGNORE)
    b = per_image_confusion(changed, target, classes, IGNORE)
    assert torch.equal(a, b)
    if bool((target == IGNORE).all()):
        assert math.isnan(float(mean_iou(a.sum(0))))
