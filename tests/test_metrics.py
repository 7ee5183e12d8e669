"""Confusion-matrix metrics against an independent numpy reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robustseg.errors import ConfigError
from robustseg.metrics import (
    ConfusionMatrix,
    accuracy_per_class,
    confusion_matrix,
    mean_class_accuracy,
    mean_image_miou,
    per_image_confusion,
    per_image_miou,
    predicted_labels,
    scores_from_confusion,
)


def numpy_reference(pred: np.ndarray, target: np.ndarray, num_classes: int, ignore: int) -> tuple:
    """Loop-based reference: confusion matrix and dataset-level mIoU."""
    cm = np.zeros((num_classes, num_classes), dtype=np.int64)
    for p, t in zip(pred.ravel(), target.ravel(), strict=True):
        if t != ignore:
            cm[t, p] += 1
    ious = []
    for c in range(num_classes):
        inter = cm[c, c]
        union = cm[c, :].sum() + cm[:, c].sum() - inter
        if union > 0:
            ious.append(inter / union)
    return cm, float(np.mean(ious))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_numpy_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    num_classes = 4
    target = rng.integers(0, num_classes, size=(3, 9, 7))
    target[rng.random(target.shape) < 0.2] = 255
    pred = rng.integers(0, num_classes, size=target.shape)
    cm_ref, miou_ref = numpy_reference(pred, target, num_classes, 255)
    metric = ConfusionMatrix(num_classes)
    metric.update(torch.from_numpy(pred[:2]), torch.from_numpy(target[:2]))
    metric.update(torch.from_numpy(pred[2:]), torch.from_numpy(target[2:]))
    np.testing.assert_array_equal(metric.matrix.numpy(), cm_ref)
    assert metric.scores().miou == pytest.approx(miou_ref)


def test_logits_are_argmaxed() -> None:
    logits = torch.randn(2, 3, 5, 5)
    target = torch.randint(0, 3, (2, 5, 5))
    a = confusion_matrix(logits, target, 3)
    b = confusion_matrix(logits.argmax(1), target, 3)
    assert torch.equal(a, b)


def test_class_permutation_invariance() -> None:
    gen = torch.Generator().manual_seed(0)
    target = torch.randint(0, 3, (2, 8, 8), generator=gen)
    pred = torch.randint(0, 3, (2, 8, 8), generator=gen)
    perm = torch.tensor([2, 0, 1])
    base = scores_from_confusion(confusion_matrix(pred, target, 3)).miou
    permuted = scores_from_confusion(confusion_matrix(perm[pred], perm[target], 3)).miou
    assert base == pytest.approx(permuted)


def test_absent_class_is_left_out_and_perfect_is_one() -> None:
    target = torch.tensor([[[0, 0, 1, 1]]])
    scores = scores_from_confusion(confusion_matrix(target, target, 3), ["a", "b", "c"])
    assert scores.miou == 1.0
    assert np.isnan(scores.per_class_iou["c"])
    assert scores.pixel_accuracy == 1.0


def test_safety_rates() -> None:
    # free_class 1: 2 obstacle pixels, 1 predicted free; 4 free pixels, 1 predicted obstacle.
    target = torch.tensor([[[0, 0, 1, 1, 1, 1, 255]]])
    pred = torch.tensor([[[0, 1, 1, 1, 1, 0, 1]]])
    scores = scores_from_confusion(confusion_matrix(pred, target, 2), free_class=1)
    assert scores.obstacle_as_free == pytest.approx(0.5)
    assert scores.free_as_obstacle == pytest.approx(0.25)
    assert scores.num_pixels == 6


def test_per_image_confusion_sums_to_dataset_matrix() -> None:
    gen = torch.Generator().manual_seed(3)
    target = torch.randint(0, 3, (4, 6, 6), generator=gen)
    pred = torch.randint(0, 3, (4, 6, 6), generator=gen)
    per_image = per_image_confusion(pred, target, 3)
    assert per_image.shape == (4, 3, 3)
    assert torch.equal(per_image.sum(0), confusion_matrix(pred, target, 3))
    single = [scores_from_confusion(m).miou for m in per_image]
    assert per_image_miou(per_image).tolist() == pytest.approx(single)


def test_bad_inputs() -> None:
    with pytest.raises(ConfigError, match="num_classes"):
        ConfusionMatrix(0)
    with pytest.raises(ConfigError, match="same shape"):
        confusion_matrix(
            torch.zeros(1, 4, 4, dtype=torch.long), torch.zeros(1, 4, 5, dtype=torch.long), 2
        )
    with pytest.raises(ConfigError, match=r"found \[7\]"):
        confusion_matrix(torch.zeros(1, 2, 2, dtype=torch.long), torch.full((1, 2, 2), 7), 2)
    with pytest.raises(ConfigError, match="logits"):
        confusion_matrix(torch.zeros(1, 5, 2, 2), torch.zeros(1, 2, 2, dtype=torch.long), 2)


def test_mean_class_accuracy_on_a_hand_made_matrix() -> None:
    # Class 0: 3 of 4 right; class 1: 1 of 2; class 2: never labelled, but predicted once.
    matrix = torch.tensor([[3, 1, 0], [0, 1, 1], [0, 0, 0]])
    acc = accuracy_per_class(matrix)
    assert acc[:2].tolist() == pytest.approx([0.75, 0.5]) and acc[2].isnan()
    assert float(mean_class_accuracy(matrix)) == pytest.approx(0.625)
    scores = scores_from_confusion(matrix)
    assert scores.mean_class_accuracy == pytest.approx(0.625)
    assert scores.pixel_accuracy == pytest.approx(4 / 6)  # aAcc weighs pixels, mAcc classes
    assert np.isnan(scores_from_confusion(torch.zeros(2, 2, dtype=torch.long)).mean_class_accuracy)


def test_mean_class_accuracy_matches_a_numpy_reference() -> None:
    rng = np.random.default_rng(4)
    target = rng.integers(0, 4, size=(2, 9, 9))
    target[target == 3] = 255  # class 3 is never labelled: left out of the mean
    pred = rng.integers(0, 4, size=target.shape)
    valid = target != 255
    recalls = [float((pred[valid & (target == c)] == c).mean()) for c in range(3)]
    matrix = confusion_matrix(torch.from_numpy(pred), torch.from_numpy(target), 4)
    assert scores_from_confusion(matrix).mean_class_accuracy == pytest.approx(np.mean(recalls))


def test_mean_image_miou_leaves_out_absent_classes_and_empty_images() -> None:
    # Image 0: only class 0, all right (class 1 absent from labels and predictions): mIoU 1.
    # Image 1: IoU 1/2 (class 0) and 2/3 (class 1). Image 2: every pixel ignored: no mIoU.
    matrices = torch.tensor([[[2, 0], [0, 0]], [[1, 1], [0, 2]], [[0, 0], [0, 0]]])
    assert mean_image_miou(matrices) == pytest.approx((1 + (0.5 + 2 / 3) / 2) / 2)
    # Not the dataset-level mIoU of the summed matrix ([[3, 1], [0, 2]]: 3/4 and 2/3).
    assert scores_from_confusion(matrices.sum(0)).miou == pytest.approx((0.75 + 2 / 3) / 2)
    assert np.isnan(mean_image_miou(matrices[2:]))
    assert np.isnan(mean_image_miou(torch.zeros(0, 2, 2, dtype=torch.long)))
    with pytest.raises(ConfigError, match=r"`matrices`.*\[2, 2\]"):
        mean_image_miou(matrices[0])


def test_mean_image_miou_from_predictions_matches_per_image_loop() -> None:
    gen = torch.Generator().manual_seed(5)
    target = torch.randint(0, 3, (5, 6, 6), generator=gen)
    target[0] = 255
    pred = torch.randint(0, 3, (5, 6, 6), generator=gen)
    per_image = per_image_confusion(pred, target, 3)
    expected = [
        numpy_reference(p.numpy(), t.numpy(), 3, 255)[1]
        for p, t in zip(pred[1:], target[1:], strict=True)
    ]
    assert mean_image_miou(per_image) == pytest.approx(float(np.mean(expected)))


@pytest.mark.parametrize("classes", [2, 3, 19])
@pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64])
def test_predicted_labels_are_argmax_with_ties_and_non_finite(
    classes: int, dtype: torch.dtype
) -> None:
    """Ties go to the first class, NaN wins, layouts and dtypes as argmax."""
    generator = torch.Generator().manual_seed(classes)
    logits = torch.randint(-2, 3, (3, classes, 9, 11), generator=generator).to(dtype)
    logits[:, :, ::2] = 0.0
    logits[:, 1:, ::3, ::2] = -0.0
    logits[0, -1, 0, 0] = float("inf")
    logits[1, -1, 1, 1] = float("nan")
    assert torch.equal(predicted_labels(logits), logits.argmax(dim=1))
    channels_last = logits.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    assert torch.equal(predicted_labels(channels_last), logits.argmax(dim=1))
