"""Sliding-window inference: the plain model at crop size, a hand-computed case, gradients."""

from __future__ import annotations

import pytest
import torch

from robustseg import ATTACKS
from robustseg.engine import build_model
from robustseg.errors import ConfigError
from robustseg.models import SegModel
from robustseg.models.sliding_window import SlidingWindow, window_starts


class WindowMean(SegModel):
    """One class whose logit is the mean of the red channel over the whole window."""

    def __init__(self) -> None:
        super().__init__(1, mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0))

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        mean = x_normalized[:, :1].mean(dim=(2, 3), keepdim=True)
        return mean.expand(-1, -1, *x_normalized.shape[-2:])


@pytest.fixture(scope="module")
def tiny() -> SegModel:
    return build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()


def test_window_starts_follow_mmsegmentation() -> None:
    assert window_starts(1024, 512, 341) == [0, 341, 512]
    assert window_starts(512, 512, 341) == [0]
    assert window_starts(100, 512, 341) == [0]
    assert window_starts(5, 2, 2) == [0, 2, 3]


def test_crop_of_the_image_size_is_the_plain_model(tiny: SegModel) -> None:
    images = torch.rand(2, 3, 32, 48)
    with torch.no_grad():
        assert torch.equal(SlidingWindow(tiny, crop=(32, 48))(images), tiny(images))


def test_overlapping_windows_average_by_hand() -> None:
    image = torch.zeros(1, 3, 2, 3)
    image[0, 0] = torch.tensor([0.1, 0.4, 0.7])  # red by column, the same in both rows
    logits = SlidingWindow(WindowMean(), crop=2, stride=1)(image)
    # Windows over columns 0-1 (mean 0.25) and 1-2 (mean 0.55); column 1 averages both.
    expected = torch.tensor([0.25, 0.4, 0.55]).expand(2, 3)
    assert logits.shape == (1, 1, 2, 3)
    assert torch.allclose(logits[0, 0], expected)


def test_image_smaller_than_the_crop_is_padded_with_the_mean_colour() -> None:
    image = torch.zeros(1, 3, 2, 1)
    image[0, 0] = 0.6
    logits = SlidingWindow(WindowMean(), crop=2)(image)
    # The 2x2 window holds the 2x1 image and a column of padding (0 = the mean colour).
    assert logits.shape == (1, 1, 2, 1)
    assert torch.allclose(logits, torch.full_like(logits, 0.3))


def test_shapes_gradients_and_an_attack_through_it(tiny: SegModel) -> None:
    slide = SlidingWindow(tiny, crop=32, stride=24)  # windows at rows 0, 24; columns 0, 8
    images = torch.rand(2, 3, 56, 40, requires_grad=True)
    logits = slide(images)
    assert logits.shape == (2, 2, 56, 40)
    logits.sum().backward()
    assert images.grad is not None and bool((images.grad != 0).any())
    labels = torch.randint(0, 2, (2, 56, 40))
    attack = ATTACKS.create("pgd", eps=0.03, steps=2, seed=0)
    adversarial = attack(slide, images.detach(), labels, sample_ids=[0, 1])
    assert float((adversarial - images.detach()).abs().max()) <= 0.03 + 1e-6


def test_features_within_one_window_and_refused_across_windows(tiny: SegModel) -> None:
    slide = SlidingWindow(tiny, crop=32)
    images = torch.rand(1, 3, 32, 32)
    logits, features = slide.forward_features(images, ["encoder.stage1"])
    plain_logits, plain = tiny.forward_features(images, ["encoder.stage1"])
    assert torch.allclose(logits, plain_logits)
    assert torch.allclose(features["encoder.stage1"], plain["encoder.stage1"])
    with pytest.raises(ConfigError, match="no larger than the sliding window"):
        slide.forward_features(torch.rand(1, 3, 48, 32), ["encoder.stage1"])


def test_bad_arguments(tiny: SegModel) -> None:
    with pytest.raises(ConfigError, match="`crop`"):
        SlidingWindow(tiny, crop=0)
    with pytest.raises(ConfigError, match="`stride`"):
        SlidingWindow(tiny, crop=16, stride=(8, 0))
    with pytest.raises(ConfigError, match="no larger than `crop`"):
        SlidingWindow(tiny, crop=16, stride=20)
    with pytest.raises(ConfigError, match="`model`"):
        SlidingWindow(torch.nn.Conv2d(3, 2, 1), crop=16)  # type: ignore[arg-type]
