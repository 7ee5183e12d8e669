"""The SEA losses (masked CE, class-balanced masked CE, JS) and the per-pixel reduction."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from attack_helpers import make_batch, make_tiny

from robustseg import ATTACKS
from robustseg.attacks.losses import (
    LOSSES,
    balanced_masked_ce_loss,
    inverse_frequency_weights,
    js_loss,
    masked_ce_loss,
)
from robustseg.attacks.steps import per_image_loss
from robustseg.errors import ConfigError

KW = {"ignore_index": 255, "step": 1, "steps": 1}


def _hand() -> tuple[torch.Tensor, torch.Tensor]:
    """One 1x4 image, 2 classes: pixels 0 and 2 correct, pixel 1 wrong, pixel 3 ignored."""
    logits = torch.tensor([[[[2.0, 0.5, -1.0, 0.0]], [[0.0, 1.5, 1.0, 3.0]]]])
    labels = torch.tensor([[[0, 0, 1, 255]]])
    return logits, labels


def _ce(logit_true: float, logit_other: float) -> float:
    return -logit_true + math.log(math.exp(logit_true) + math.exp(logit_other))


def test_masked_ce_is_ce_over_correct_pixels_on_a_hand_example() -> None:
    logits, labels = _hand()
    # Correct: pixel 0 (class 0: 2.0 vs 0.0) and pixel 2 (class 1: 1.0 vs -1.0); 3 valid.
    expected = (_ce(2.0, 0.0) + _ce(1.0, -1.0)) / 3
    got = masked_ce_loss(logits, labels, targeted=False, **KW)
    assert float(got) == pytest.approx(expected, rel=1e-6)
    per_pixel = masked_ce_loss(logits, labels, targeted=False, reduction="none", **KW)
    expected_map = [_ce(2.0, 0.0), 0.0, _ce(1.0, -1.0), 0.0]
    assert per_pixel.flatten().tolist() == pytest.approx(expected_map, rel=1e-6)
    # Targeted (labels are the target): CE over the one pixel not yet at its target, negated.
    targeted = masked_ce_loss(logits, labels, targeted=True, **KW)
    assert float(targeted) == pytest.approx(-_ce(0.5, 1.5) / 3, rel=1e-6)


def test_masked_ce_mask_is_detached() -> None:
    logits, labels = _hand()
    logits.requires_grad_(True)
    (grad,) = torch.autograd.grad(masked_ce_loss(logits, labels, targeted=False, **KW), logits)
    assert torch.equal(grad[..., 1], torch.zeros(1, 2, 1)), "the wrong pixel gets no gradient"
    assert torch.equal(grad[..., 3], torch.zeros(1, 2, 1)), "the ignored pixel gets none"
    assert float(grad[..., 0].abs().sum()) > 0


def test_inverse_frequency_weights_per_image() -> None:
    labels = torch.tensor([[[0, 0, 0, 1, 255, 255]], [[2, 2, 1, 1, 1, 1]]])
    weights = inverse_frequency_weights(labels, 3, ignore_index=255)
    # Image 0: 4 valid, 2 classes: 4 / (2 * 3) for class 0, 4 / (2 * 1) for class 1.
    # Image 1: 6 valid, 2 classes: 6 / (2 * 4) for class 1, 6 / (2 * 2) for class 2.
    expected = torch.tensor([[4 / 6, 2.0, 0.0], [0.0, 6 / 8, 6 / 4]])
    torch.testing.assert_close(weights, expected)
    # Each present class carries the same total weight; the weighted pixels sum to n_i.
    for image, valid in ((0, 4), (1, 6)):
        counts = torch.bincount(labels[image][labels[image] != 255], minlength=3).float()
        assert float((counts * weights[image]).sum()) == pytest.approx(valid)


def test_balanced_masked_ce_weights_each_pixel_by_its_class() -> None:
    logits, labels = _hand()
    # Valid labels 0, 0, 1: weights 3 / (2 * 2) = 0.75 for class 0, 3 / (2 * 1) = 1.5 for 1.
    expected = (0.75 * _ce(2.0, 0.0) + 1.5 * _ce(1.0, -1.0)) / 3
    got = balanced_masked_ce_loss(logits, labels, targeted=False, **KW)
    assert float(got) == pytest.approx(expected, rel=1e-6)
    explicit = balanced_masked_ce_loss(
        logits, labels, targeted=False, class_weights=[2.0, 0.5], **KW
    )
    assert float(explicit) == pytest.approx((2.0 * _ce(2.0, 0.0) + 0.5 * _ce(1.0, -1.0)) / 3)


def test_balanced_masked_ce_of_one_image_ignores_its_batch_mates() -> None:
    logits = torch.randn(2, 3, 5, 6, generator=torch.Generator().manual_seed(0))
    labels = torch.randint(0, 3, (2, 5, 6), generator=torch.Generator().manual_seed(1))
    labels[1] = 2  # a batch-mate with a very different class balance
    pair = balanced_masked_ce_loss(logits, labels, targeted=False, reduction="none", **KW)
    alone = balanced_masked_ce_loss(logits[:1], labels[:1], targeted=False, reduction="none", **KW)
    torch.testing.assert_close(pair[:1], alone)


def test_class_weights_of_the_wrong_length_are_refused() -> None:
    logits, labels = _hand()
    with pytest.raises(ConfigError, match=r"`class_weights` to hold one weight per class \(2\)"):
        balanced_masked_ce_loss(logits, labels, targeted=False, class_weights=[1.0], **KW)
    model = make_tiny()
    images, labels3 = make_batch(1)
    attack = ATTACKS.create("apgd", loss="balanced-masked-ce", class_weights=[1.0, 2.0], steps=2)
    with pytest.raises(ConfigError, match=r"one weight per class \(3\), but got 2"):
        attack(model, images, labels3)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"loss": "ce", "class_weights": [1.0, 1.0, 1.0]}, "no loss of this attack takes them"),
        ({"loss": "balanced-masked-ce", "class_weights": [1.0, -1.0]}, "finite floats >= 0"),
        ({"loss": "balanced-masked-ce", "class_weights": "1,2"}, "`class_weights`"),
        ({"loss": "balanced-masked-ce", "class_weights": []}, "`class_weights`"),
    ],
)
def test_class_weights_checked_at_construction(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        ATTACKS.create("apgd", **kwargs)


def test_js_is_bounded_and_zero_at_a_perfect_prediction() -> None:
    perfect = torch.tensor([[[[60.0]], [[-60.0]]]])  # p_y = 1 for label 0
    hopeless = torch.tensor([[[[-60.0]], [[60.0]]]])  # p_y = 0 for label 0
    label = torch.zeros(1, 1, 1, dtype=torch.long)
    assert float(js_loss(perfect, label, targeted=False, **KW)) == pytest.approx(0.0, abs=1e-7)
    assert float(js_loss(hopeless, label, targeted=False, **KW)) == pytest.approx(math.log(2))
    logits = 5 * torch.randn(3, 4, 6, 7, generator=torch.Generator().manual_seed(2))
    labels = torch.randint(0, 4, (3, 6, 7), generator=torch.Generator().manual_seed(3))
    per_pixel = js_loss(logits, labels, targeted=False, reduction="none", **KW)
    assert float(per_pixel.min()) >= 0.0 and float(per_pixel.max()) <= math.log(2) + 1e-7


def test_js_equals_the_definition() -> None:
    """JS(p, onehot) = (KL(p || m) + KL(q || m)) / 2, m = (p + q) / 2, in float64."""
    gen = torch.Generator().manual_seed(4)
    logits = torch.randn(2, 4, 5, 6, generator=gen, dtype=torch.float64)
    labels = torch.randint(0, 4, (2, 5, 6), generator=gen)
    labels[0, 0] = 255
    p = logits.softmax(dim=1)
    q = F.one_hot(labels.clamp(0, 3), 4).permute(0, 3, 1, 2).double()
    m = (p + q) / 2
    kl_q = torch.where(q > 0, q * (q.clamp(min=1e-300) / m).log(), 0.0)
    js = 0.5 * ((p * (p / m).log()).sum(1) + kl_q.sum(1))
    valid = labels != 255
    got = js_loss(logits, labels, targeted=False, **KW)
    torch.testing.assert_close(got, js[valid].mean())
    assert float(js_loss(logits, labels, targeted=True, **KW)) == pytest.approx(-float(got))


@pytest.mark.parametrize(
    "name", ["ce", "segpgd", "cospgd", "masked-ce", "balanced-masked-ce", "js"]
)
def test_per_pixel_reduction_sums_to_the_scalar(name: str) -> None:
    gen = torch.Generator().manual_seed(5)
    logits = torch.randn(2, 3, 5, 6, generator=gen)
    labels = torch.randint(0, 3, (2, 5, 6), generator=gen)
    labels[1, :2] = 255
    loss = LOSSES.get(name)
    for targeted in (False, True):
        args = {"ignore_index": 255, "step": 2, "steps": 4, "targeted": targeted}
        per_pixel = loss(logits, labels, reduction="none", **args)
        assert per_pixel.shape == labels.shape
        assert float(per_pixel[labels == 255].abs().sum()) == 0.0
        scalar = loss(logits, labels, **args)
        torch.testing.assert_close(per_pixel.sum() / (labels != 255).sum(), scalar)


def test_unknown_reduction_refused() -> None:
    logits, labels = _hand()
    with pytest.raises(ConfigError, match=r"`reduction` to be one of 'mean', 'none'"):
        masked_ce_loss(logits, labels, targeted=False, reduction="sum", **KW)


def test_per_image_loss_of_a_plugin_loss_without_reduction_is_per_slice() -> None:
    """A loss that cannot give per-pixel values is called once per image slice; for a
    mean-type loss that equals the reduction of the per-pixel map."""
    gen = torch.Generator().manual_seed(6)
    logits = torch.randn(3, 3, 5, 6, generator=gen)
    labels = torch.randint(0, 3, (3, 5, 6), generator=gen)
    labels[2, :3] = 255

    def plain_ce(logits: torch.Tensor, labels: torch.Tensor, *, ignore_index: int, **unused):
        return F.cross_entropy(logits, labels, ignore_index=ignore_index)

    args = {"ignore_index": 255, "step": 1, "steps": 1, "targeted": False}
    sliced = per_image_loss(plain_ce, logits, labels, **args)
    reduced = per_image_loss(LOSSES.get("ce"), logits, labels, **args)
    assert sliced.shape == (3,)
    torch.testing.assert_close(sliced, reduced)


@pytest.mark.parametrize("name", ["apgd", "sea", "pgd"])
def test_unknown_loss_name_suggests_the_closest(name: str) -> None:
    key = "losses" if name == "sea" else "loss"
    value: object = ["maskd-ce"] if name == "sea" else "maskd-ce"
    with pytest.raises(
        ConfigError, match=r"Unknown attack loss 'maskd-ce'. Did you mean 'masked-ce'"
    ):
        ATTACKS.create(name, **{key: value})
