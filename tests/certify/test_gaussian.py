"""The ``gaussian`` defense: Gaussian data augmentation (Cohen et al. 2019)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from robustseg import DATASETS, DEFENSES
from robustseg.defenses import GaussianAugmentation
from robustseg.engine import TrainConfig, build_model, load_model, train
from robustseg.errors import ConfigError


def _batch() -> tuple[torch.Tensor, torch.Tensor]:
    data = DATASETS.create("synthetic-indoor", split="train", image_size=32, num_items=4, seed=0)
    return torch.stack([data[i][0] for i in range(4)]), torch.stack([data[i][1] for i in range(4)])


def test_noise_is_per_image_unclipped_and_of_scale_sigma() -> None:
    defense = GaussianAugmentation(sigma=0.5, seed=1)
    images = torch.full((4, 3, 32, 32), 0.5)
    noisy = defense.noisy(images, sample_ids=[3, 4, 5, 6])
    assert float((noisy - images).std()) == pytest.approx(0.5, rel=0.05)
    assert float(noisy.min()) < 0.0 and float(noisy.max()) > 1.0  # not clipped
    alone = defense.noisy(images[1:2], sample_ids=[4])
    assert torch.equal(alone[0], noisy[1])  # independent of batch-mates
    assert not torch.equal(defense.noisy(images, sample_ids=[7, 8, 9, 10]), noisy)


def test_clean_share_leaves_images_clean() -> None:
    images = torch.full((64, 3, 4, 4), 0.5)
    noisy = GaussianAugmentation(sigma=0.25, clean_share=0.5).noisy(images, range(64))
    clean = (noisy == images).flatten(1).all(dim=1)
    assert 16 < int(clean.sum()) < 48
    assert not (GaussianAugmentation(sigma=0.25).noisy(images, range(64)) == images).all()


@pytest.mark.parametrize(
    ("key", "value"), [("sigma", 0.0), ("sigma", -1.0), ("clean_share", 1.0), ("clean_share", -0.1)]
)
def test_bad_arguments_name_the_key(key: str, value: float) -> None:
    with pytest.raises(ConfigError, match=f"`{key}`"):
        DEFENSES.create("gaussian", **{key: value})


def test_trains_from_scratch_and_fine_tunes_a_given_model(tmp_path: Path) -> None:
    data = DATASETS.create("synthetic-indoor", split="train", image_size=32, num_items=4, seed=0)
    config = TrainConfig(epochs=1, batch_size=2, device="cpu", lr=0.01)
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    scratch = train(model, DEFENSES.create("none"), data, config=config, out_dir=tmp_path / "a")
    base, _ = load_model(tmp_path / "a" / "best.safetensors")
    before = {k: v.clone() for k, v in base.state_dict().items()}
    defense = DEFENSES.create("gaussian", sigma=0.25)
    tuned = train(base, defense, data, config=config, out_dir=tmp_path / "b")
    assert math.isfinite(tuned.history[0]["train"]["ce_noisy"])
    changed = [k for k, v in tuned.model.state_dict().items() if not torch.equal(v, before[k])]
    assert changed  # the given model's weights were trained further
    again, meta = load_model(tmp_path / "b" / "best.safetensors")
    assert meta["defense"] == defense.describe()
    assert scratch.epochs_completed == 1
    images, labels = _batch()
    loss, logs = defense.loss(again.train(), images, labels, sample_ids=[0, 1, 2, 3])
    assert math.isfinite(float(loss.detach())) and logs["total"] == logs["ce_noisy"]
    assert again.check_inputs  # the input checks are back on after the noisy pass
