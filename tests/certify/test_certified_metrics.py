"""Certified metrics from per-image [C, C + 1] counts (robustseg.certify.metrics)."""

from __future__ import annotations

import json
import math

import pytest
import torch

from robustseg.certify import ABSTAIN, certified_confusion, certified_scores
from robustseg.errors import ConfigError

A = ABSTAIN
# One image, 2 classes (0 obstacle, 1 free), 8 pixels, one label ignored.
LABELS = torch.tensor([[[0, 0, 0, 0, 1, 1, 1, 255]]])
CERTIFIED = torch.tensor([[[0, 0, 1, A, 1, 1, A, 0]]])
SMOOTHED = torch.tensor([[[0, 0, 1, 1, 1, 1, 0, 0]]])


def test_counts_put_abstained_pixels_in_the_last_column() -> None:
    counts = certified_confusion(CERTIFIED, LABELS, num_classes=2)
    assert counts.shape == (1, 2, 3)
    assert counts[0].tolist() == [[2, 1, 1], [0, 2, 1]]


def test_scores_count_an_abstained_pixel_as_wrong() -> None:
    matrix = certified_confusion(CERTIFIED, LABELS, 2).sum(dim=0)
    smoothed = torch.tensor([[2, 2], [1, 2]])
    scores = certified_scores(
        matrix, radius=0.25, smoothed=smoothed, class_names=["obstacle", "free"], free_class=1
    )
    # obstacle: TP 2, FN 2 (one free, one abstained), FP 0 -> 2/4; free: TP 2, FN 1, FP 1 -> 2/4
    assert scores.certified_per_class_iou == {"obstacle": 0.5, "free": 0.5}
    assert scores.certified_miou == 0.5
    assert scores.certified_pixel_accuracy == pytest.approx(4 / 7)
    assert scores.abstain_rate == pytest.approx(2 / 7)
    assert scores.certified_obstacle_as_free == pytest.approx(1 / 4)
    assert scores.certified_free_recall == pytest.approx(2 / 3)
    assert scores.obstacle_as_free_bound == pytest.approx(2 / 4)  # free + abstained
    assert scores.smoothed_miou == pytest.approx((2 / 5 + 2 / 5) / 2)
    assert scores.num_pixels == 7 and scores.radius == 0.25
    json.dumps(scores.to_dict())


def test_per_image_counts_sum_to_the_batch_scores() -> None:
    labels = torch.cat([LABELS, LABELS.flip(-1)])
    certified = torch.cat([CERTIFIED, SMOOTHED])
    per_image = certified_confusion(certified, labels, 2)
    whole = certified_scores(per_image.sum(dim=0), radius=0.0)
    split = certified_scores(per_image[:1].sum(0) + per_image[1:].sum(0), radius=0.0)
    assert whole == split


def test_no_free_class_no_free_space_rates_and_all_abstained_is_zero() -> None:
    counts = certified_confusion(torch.full_like(LABELS, A), LABELS, 2).sum(dim=0)
    scores = certified_scores(counts, radius=0.5)
    assert scores.certified_obstacle_as_free is None and scores.certified_free_recall is None
    assert scores.certified_miou == 0.0 and scores.abstain_rate == 1.0
    assert math.isnan(scores.smoothed_miou)


def test_bad_counts_and_predictions_are_refused() -> None:
    with pytest.raises(ConfigError, match=r"\[C, C \+ 1\]"):
        certified_scores(torch.zeros(2, 2), radius=0.0)
    with pytest.raises(ConfigError, match="ABSTAIN"):
        certified_confusion(torch.full_like(LABELS, 7), LABELS, 2)
    with pytest.raises(ConfigError, match="label values"):
        certified_confusion(CERTIFIED, torch.full_like(LABELS, 2), 2)
    with pytest.raises(ConfigError, match="free_class"):
        certified_scores(torch.zeros(2, 3), radius=0.0, free_class=2)
