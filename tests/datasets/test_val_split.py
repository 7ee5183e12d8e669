"""A validation split carved from a training split: seeded, by scene, recorded in describe()."""

from __future__ import annotations

import doctest
import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from robustseg import DATASETS
from robustseg.datasets import val_split
from robustseg.datasets.val_split import CarvedSplit, carve_validation, holdout_indices
from robustseg.errors import ConfigError

# Three scenes of different sizes and image sizes: 4, 3 and 5 positive images.
SCENES = {"corridor": ((24, 32), 4), "hall": ((32, 24), 3), "lab": ((40, 40), 5)}


@pytest.fixture
def freespace_root(tmp_path: Path, save_image: Callable[..., Path]) -> Path:
    """The paper's layout with real PNGs: three scenes, each at its own size."""
    rng = np.random.default_rng(0)
    for scene, ((h, w), count) in SCENES.items():
        for split in ("positive", "challenging"):
            for i in range(count if split == "positive" else 1):
                rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
                label = np.zeros((h, w), dtype=np.uint8)
                label[h // 2 :] = 255
                save_image(tmp_path / scene / split / "images" / f"{i:03d}.png", rgb)
                save_image(tmp_path / scene / split / "labels" / f"{i:03d}.png", label)
    return tmp_path


def test_the_module_example_runs() -> None:
    result = doctest.testmod(val_split, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_indices_are_disjoint_complete_sorted_and_seeded() -> None:
    train, val, used = holdout_indices(50, fraction=0.2, seed=3)
    assert used == "item" and len(val) == 10
    assert sorted(train + val) == list(range(50)) and not set(train) & set(val)
    assert train == sorted(train) and val == sorted(val)
    assert holdout_indices(50, fraction=0.2, seed=3) == (train, val, used)
    assert holdout_indices(50, fraction=0.2, seed=4)[1] != val


def test_at_least_one_item_each_side() -> None:
    assert len(holdout_indices(5, fraction=0.01)[1]) == 1  # rounds to 0: still one held out
    train, val, _ = holdout_indices(5, fraction=0.99)
    assert len(train) == 1 and len(val) == 4  # one left for training
    train, val, _ = holdout_indices(2, fraction=0.5)
    assert len(train) == len(val) == 1


def test_scenes_stay_on_one_side() -> None:
    scenes = [f"s{i % 7}" for i in range(70)] + [None, None]  # 7 scenes of 10, 2 loose items
    for seed in range(10):
        train, val, used = holdout_indices(72, fraction=0.3, seed=seed, scenes=scenes)
        assert used == "scene"
        assert not {scenes[i] for i in train if scenes[i]} & {scenes[i] for i in val if scenes[i]}
        assert sorted(train + val) == list(range(72))
        assert abs(len(val) - 0.3 * 72) <= 10  # closest whole-scene count to the fraction


def test_one_scene_falls_back_to_items_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="robustseg.datasets.val_split"):
        _, val, used = holdout_indices(10, fraction=0.2, scenes=["room"] * 10)
    assert used == "item" and len(val) == 2
    assert "near-duplicate" in caplog.text
    with pytest.raises(ConfigError, match=r"at least 2 scenes.*has 1"):
        holdout_indices(10, fraction=0.2, scenes=["room"] * 10, by="scene")


@pytest.mark.parametrize("fraction", [0, 1, 1.5, -0.1, True, "0.1", None])
def test_bad_fractions(fraction: object) -> None:
    with pytest.raises(ConfigError, match=r"`val_fraction` to be a float in \(0, 1\)"):
        holdout_indices(10, fraction=fraction)  # type: ignore[arg-type]


def test_too_small_or_bad_grouping() -> None:
    with pytest.raises(ConfigError, match=r"at least 2 items.*has 1"):
        holdout_indices(1, fraction=0.5)
    with pytest.raises(ConfigError, match="Did you mean 'scene'"):
        holdout_indices(10, by="scen")
    with pytest.raises(ConfigError, match="one scene per item"):
        holdout_indices(3, scenes=["a", "b"])


def test_freespace_folder_held_out_by_scene(freespace_root: Path) -> None:
    train_set = DATASETS.create(
        "freespace-folder", split="train", root=freespace_root, augment=True, seed=1
    )
    plain = DATASETS.create("freespace-folder", split="train", root=freespace_root, seed=1)
    assert train_set.item_scenes() == [s for s, (_, n) in SCENES.items() for _ in range(n)]
    train, val = carve_validation(train_set, fraction=0.3, seed=0, val_source=plain)
    assert isinstance(val, CarvedSplit) and val.split == "val" and train.split == "train"
    assert len(train) + len(val) == 12
    val_scenes = {plain.item_scenes()[i] for i in val.indices}
    train_scenes = {plain.item_scenes()[i] for i in train.indices}
    assert val_scenes and train_scenes and not val_scenes & train_scenes
    # Validation items are the unaugmented images, the training part the augmented ones.
    for k, i in enumerate(val.indices):
        assert torch.equal(val[k][0], plain[i][0]) and torch.equal(val[k][1], plain[i][1])
    assert val.item_sizes() == [plain.item_sizes()[i] for i in val.indices]
    train.set_epoch(2)
    assert train_set.epoch == 2
    assert torch.equal(train[0][0], train_set[train.indices[0]][0])


def test_describe_records_the_split(freespace_root: Path) -> None:
    data = DATASETS.create("freespace-folder", split="train", root=freespace_root)
    train, val = carve_validation(data, fraction=0.3, seed=0)
    described = val.describe()
    assert described["split"] == "val" and described["num_items"] == len(val)
    assert described["carved"]["by"] == "scene" and described["carved"]["part"] == "val"
    assert described["files_digest"] == data.describe()["files_digest"]
    assert train.describe()["carved"]["part"] == "train"
    # Another fraction or seed is another validation split, so another description (and
    # cache key), even where the same items happen to be held out.
    others = [carve_validation(data, fraction=0.6, seed=0), carve_validation(data, seed=5)]
    keys = {str(val.describe())} | {str(v.describe()) for _, v in others}
    assert len(keys) == 3


def test_augmented_split_needs_an_unaugmented_source(freespace_root: Path) -> None:
    augmented = DATASETS.create(
        "freespace-folder", split="train", root=freespace_root, augment=True
    )
    with pytest.raises(ConfigError, match="`val_source`"):
        carve_validation(augmented)
    other = DATASETS.create("freespace-folder", split="train", root=freespace_root, scenes="lab")
    with pytest.raises(ConfigError, match="holds 5 other items"):
        carve_validation(augmented, val_source=other)


def test_camvid_is_held_out_by_sequence(camvid: Path) -> None:
    data = DATASETS.create("camvid", split="train", root=camvid)
    scenes = data.item_scenes()
    assert scenes is not None and len(set(scenes)) >= 2
    train, val = carve_validation(data, fraction=0.2, seed=0)
    assert val.describe()["carved"]["by"] == "scene"
    assert not {scenes[i] for i in train.indices} & {scenes[i] for i in val.indices}
    assert len(train) + len(val) == len(data)


def test_folder_scenes_are_sub_directories(tmp_path: Path, save_image: Callable[..., Path]) -> None:
    for site in ("site1", "site2", "site3"):
        for i in range(2):
            save_image(tmp_path / "images" / site / f"{i}.png", np.zeros((8, 8, 3), np.uint8))
            save_image(tmp_path / "masks" / site / f"{i}.png", np.zeros((8, 8), np.uint8))
    data = DATASETS.create("folder", root=tmp_path, class_names=["a", "b"], recursive=True)
    assert data.item_scenes() == ["site1", "site1", "site2", "site2", "site3", "site3"]
    train, val = carve_validation(data, fraction=0.3, seed=1)
    assert (
        len(train) == 4 and len(val) == 2 and len({data.item_scenes()[i] for i in val.indices}) == 1
    )
    flat = DATASETS.create(
        "folder",
        root=tmp_path,
        class_names=["a", "b"],
        images_dir="images/site1",
        masks_dir="masks/site1",
    )
    assert flat.item_scenes() is None  # no sub-directories: items of their own


def test_the_bench_holds_out_only_for_the_default_val_split(freespace_root: Path) -> None:
    from robustseg.bench.config import BenchConfig
    from robustseg.bench.splits import build_train_val

    base = {"dataset": "freespace-folder", "data_root": str(freespace_root), "image_size": 16}
    # freespace-folder has no 'val' split: the default falls back to a held-out share.
    train, val = build_train_val(BenchConfig(**base, val_fraction=0.3))
    assert isinstance(val, CarvedSplit) and len(train) + len(val) == 12
    # A val_split the config names must exist: a typo is refused, not quietly held out.
    with pytest.raises(ConfigError, match=r"`val_split`: Unknown split 'vall'") as info:
        build_train_val(BenchConfig(**base, val_split="vall", val_fraction=0.3))
    assert info.value.hint == "available splits: train, test"


def test_the_bench_refuses_a_mistyped_val_split_of_a_dataset_that_has_one() -> None:
    from robustseg.bench.config import BenchConfig
    from robustseg.bench.splits import build_train_val

    config = BenchConfig(dataset="synthetic-indoor", image_size=16, val_split="valid")
    with pytest.raises(ConfigError, match="`val_split`: Unknown split 'valid'"):
        build_train_val(config)
    assert build_train_val(BenchConfig(dataset="synthetic-indoor", image_size=16))[1] is not None
