"""Attacking the first images of a split and writing what the attack did (inspection.attack_run)."""

from __future__ import annotations

import doctest
import importlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from batch_rounding import assert_confusions_match
from PIL import Image

from robustseg import ATTACKS, DATASETS
from robustseg.datasets import SegDataset
from robustseg.engine import build_model, evaluate
from robustseg.errors import ConfigError
from robustseg.inspection.attack_run import run_attack
from robustseg.visualize import amplified_perturbation, image_to_uint8


@pytest.fixture(scope="module")
def data() -> Any:
    return DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=4, seed=1)


@pytest.fixture(scope="module")
def model() -> Any:
    return build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()


def test_scores_are_the_evaluation_scores(data: Any, model: Any) -> None:
    attack = ATTACKS.create("pgd", eps=0.04, steps=2, seed=0)
    run = run_attack(model, data, attack, num_images=3, batch_size=2, device="cpu")
    assert run.attack == attack.describe() and run.title == "pgd eps=0.04"
    assert [row["index"] for row in run.per_image] == [0, 1, 2]
    # The same numbers as evaluate on the first three images, at another batch size.
    clean = evaluate(model, data, batch_size=3, limit=3)
    attacked = evaluate(model, data, attack=attack, batch_size=3, limit=3)
    assert_confusions_match(run.clean.per_image_confusion, clean.per_image_confusion)
    assert_confusions_match(run.adversarial.per_image_confusion, attacked.per_image_confusion)
    clean_scores, adv_scores = run.scores()
    assert clean_scores.miou == pytest.approx(clean.miou)
    assert adv_scores.miou == pytest.approx(attacked.miou) and adv_scores.miou < clean_scores.miou
    for i, row in enumerate(run.per_image):
        delta = run.adversarial.inputs[i] - data[i][0]
        assert row["linf"] == pytest.approx(float(delta.abs().max()))
        assert row["l2"] == pytest.approx(float(delta.norm()), rel=1e-5)
        assert row["linf"] <= 0.04 + 1e-6
        assert row["clean_miou"] == clean.per_image_miou[i]
        assert row["adversarial_miou"] == attacked.per_image_miou[i]


def test_write_puts_images_panels_and_summary(data: Any, model: Any, tmp_path: Path) -> None:
    attack = ATTACKS.create("fgsm", eps=0.05)
    run = run_attack(model, data, attack, num_images=9, batch_size=3)  # 9 > 4 items
    summary_path = run.write(tmp_path / "out", about={"model": {"fresh": "x"}})
    for folder in ("adversarial", "perturbation", "panels"):
        names = sorted(p.name for p in (tmp_path / "out" / folder).iterdir())
        assert names == [f"{i:05d}.png" for i in range(4)]
    adversarial = run.adversarial.inputs
    assert adversarial is not None
    with Image.open(tmp_path / "out" / "adversarial" / "00002.png") as png:
        assert np.array_equal(np.asarray(png), image_to_uint8(adversarial[2]))
    with Image.open(tmp_path / "out" / "perturbation" / "00001.png") as png:
        expected, _ = amplified_perturbation(data[1][0], adversarial[1])
        assert np.array_equal(np.asarray(png), expected)
    with Image.open(tmp_path / "out" / "panels" / "00000.png") as png:
        assert png.width > 4 * 32 and png.height > 160
    summary = json.loads(summary_path.read_text())
    assert summary["model"] == {"fresh": "x"} and summary["num_images"] == 4
    assert summary["attack"]["name"] == "fgsm"
    assert set(summary["clean"]) >= {"miou", "pixel_accuracy", "obstacle_as_free", "per_class_iou"}
    assert len(summary["per_image"]) == 4


def test_bad_counts_and_mixed_sizes(data: Any, model: Any) -> None:
    attack = ATTACKS.create("fgsm", eps=0.05)
    with pytest.raises(ConfigError, match="num_images"):
        run_attack(model, data, attack, num_images=0)

    with pytest.raises(ConfigError, match="one size"):
        mixed = Mixed(DATASETS.create("synthetic-indoor", split="test", image_size=48, num_items=2))
        run_attack(model, mixed, attack, num_images=2, batch_size=1)


class Mixed(SegDataset):
    """Two images of different sizes (cropped from another dataset)."""

    def __init__(self, base: Any) -> None:
        super().__init__("test", base.class_names, free_class=base.free_class)
        self.base = base

    def __len__(self) -> int:
        return 2

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        image, mask = self.base[index]
        side = 48 if index == 0 else 32
        return image[:, :side, :side], mask[:side, :side]


@pytest.mark.parametrize(
    "name",
    [
        "robustseg.inspection.attack_run",
        "robustseg.attacks.for_dataset",
        "robustseg.datasets.checkpoint_data",
    ],
)
def test_module_examples(name: str) -> None:
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
