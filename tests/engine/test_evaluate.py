"""Evaluation: dataset-level scores, per-image matrices, attacks with per-image seeds."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch
from batch_rounding import assert_confusions_match

from robustseg import ATTACKS, DATASETS
from robustseg.datasets import SegDataset
from robustseg.engine import EvalResult, build_model, evaluate
from robustseg.errors import ConfigError


@pytest.fixture(scope="module")
def data() -> Any:
    return DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=5, seed=2)


@pytest.fixture(scope="module")
def model() -> Any:
    return build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()


def numpy_scores(pred: np.ndarray, target: np.ndarray, num_classes: int) -> tuple[float, float]:
    valid = target != 255
    ious = []
    for c in range(num_classes):
        inter = np.sum((pred == c) & (target == c) & valid)
        union = np.sum(((pred == c) | (target == c)) & valid)
        if union:
            ious.append(inter / union)
    accuracy = np.sum((pred == target) & valid) / np.sum(valid)
    return float(np.mean(ious)), float(accuracy)


def test_clean_scores_match_a_reference(data: Any, model: Any) -> None:
    result = evaluate(model, data, batch_size=2, device="cpu", keep_predictions=True)
    assert result.n_images == 5 and result.attack is None
    images = torch.stack([data[i][0] for i in range(5)])
    masks = torch.stack([data[i][1] for i in range(5)])
    with torch.no_grad():
        pred = model(images).argmax(1)
    assert result.predictions is not None
    assert torch.equal(result.predictions.long(), pred)
    miou, accuracy = numpy_scores(pred.numpy(), masks.numpy(), 2)
    assert result.miou == pytest.approx(miou)
    assert result.pixel_accuracy == pytest.approx(accuracy)
    assert set(result.per_class_iou) == {"obstacle", "free"}
    assert result.per_image_confusion.shape == (5, 2, 2)
    assert result.per_image_confusion.dtype == torch.int64
    assert torch.equal(result.per_image_confusion.sum(0), result.confusion)
    for i in range(5):
        expected, _ = numpy_scores(pred[i].numpy(), masks[i].numpy(), 2)
        assert result.per_image_miou[i] == pytest.approx(expected)
    # Free-space safety rates from the labels: obstacle pixels predicted free and vice versa.
    obstacle = masks == 0
    free = masks == 1
    assert result.obstacle_as_free == pytest.approx(float((pred[obstacle] == 1).float().mean()))
    assert result.free_as_obstacle == pytest.approx(float((pred[free] == 0).float().mean()))
    summary = result.to_dict()
    assert summary["n_images"] == 5 and summary["confusion"] == result.confusion.tolist()


def test_attack_lowers_scores_and_is_batch_independent(data: Any, model: Any) -> None:
    attack = ATTACKS.create("pgd", eps=0.05, steps=3, seed=0)
    clean = evaluate(model, data, batch_size=5, device="cpu")
    attacked = evaluate(model, data, attack=attack, batch_size=5, device="cpu")
    rebatched = evaluate(model, data, attack=attack, batch_size=2, device="cpu")
    assert attacked.attack == attack.describe()
    assert attacked.pixel_accuracy < clean.pixel_accuracy
    # Sample ids are the dataset indices: the batch an image lands in does not matter.
    assert_confusions_match(attacked.per_image_confusion, rebatched.per_image_confusion)
    assert not model.training


def test_worst_case_picks_the_worst_attack_per_image(data: Any, model: Any) -> None:
    weak = evaluate(model, data, attack=ATTACKS.create("fgsm", eps=0.01), batch_size=5)
    strong = evaluate(model, data, attack=ATTACKS.create("pgd", eps=0.05, steps=3), batch_size=5)
    clean = evaluate(model, data, batch_size=5)
    worst = EvalResult.worst_case([clean, weak, strong])
    per_image = np.nan_to_num(
        np.array([clean.per_image_miou, weak.per_image_miou, strong.per_image_miou]), nan=1.0
    )
    assert worst.per_image_miou == pytest.approx(per_image.min(axis=0).tolist())
    assert worst.n_images == 5
    assert worst.attack is not None and len(worst.attack["worst_case_of"]) == 3
    with pytest.raises(ConfigError, match="at least one"):
        EvalResult.worst_case([])


class Plain(SegDataset):
    """Three classes, no free-space class, some unlabeled pixels."""

    def __init__(self) -> None:
        super().__init__("test", ["a", "b", "c"])
        generator = torch.Generator().manual_seed(0)
        self.images = torch.rand(3, 3, 32, 32, generator=generator)
        self.masks = torch.randint(0, 3, (3, 32, 32), generator=generator)
        self.masks[0] = 255  # an image with nothing labeled

    def __len__(self) -> int:
        return 3

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.images[index], self.masks[index]


def test_dataset_without_free_class_and_unlabeled_image() -> None:
    model = build_model("segformer", variant="tiny", num_classes=3, seed=0)
    result = evaluate(model, Plain(), batch_size=2)
    assert result.obstacle_as_free is None and result.free_as_obstacle is None
    assert math.isnan(result.per_image_miou[0])
    assert not math.isnan(result.miou)
    assert int(result.per_image_confusion[0].sum()) == 0


def test_bad_arguments(data: Any, model: Any) -> None:
    with pytest.raises(ConfigError, match="batch_size"):
        evaluate(model, data, batch_size=0)
    with pytest.raises(ConfigError, match="device"):
        evaluate(model, data, device="gpu?")


def test_limit_evaluates_the_first_items(data: Any, model: Any) -> None:
    attack = ATTACKS.create("pgd", eps=0.05, steps=1, seed=0)
    full = evaluate(model, data, attack=attack, batch_size=2)
    first = evaluate(model, data, attack=attack, batch_size=2, limit=3)
    assert first.n_images == 3
    # The sample ids stay the dataset indices: the first three images are attacked alike.
    assert_confusions_match(first.per_image_confusion, full.per_image_confusion[:3])
    assert evaluate(model, data, batch_size=2, limit=50).n_images == 5
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ConfigError, match="`limit` to be an int >= 1"):
            evaluate(model, data, limit=bad)


def test_keep_inputs_keeps_what_the_model_was_scored_on(data: Any, model: Any) -> None:
    attack = ATTACKS.create("pgd", eps=0.05, steps=1, seed=0)
    result = evaluate(
        model, data, attack=attack, batch_size=2, keep_inputs=True, keep_predictions=True
    )
    images = torch.stack([data[i][0] for i in range(5)])
    masks = torch.stack([data[i][1] for i in range(5)])
    expected = attack(model, images, masks, sample_ids=list(range(5)))
    assert result.inputs is not None and result.inputs.dtype == torch.float32
    assert torch.allclose(result.inputs, expected, atol=1e-6)
    assert result.predictions is not None
    with torch.no_grad():
        assert torch.equal(result.predictions.long(), model(result.inputs).argmax(1))
    clean = evaluate(model, data, batch_size=2, keep_inputs=True)
    assert clean.inputs is not None and torch.equal(clean.inputs, images)
    assert evaluate(model, data, batch_size=2).inputs is None
