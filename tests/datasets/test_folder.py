"""folder: images + masks paired by stem, class maps, split list files."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from robustseg import DATASETS
from robustseg.datasets import FolderDataset
from robustseg.errors import ConfigError, DataError

H, W = 16, 24
CLASS_MAP = {3: 1, 4: 1, 11: "ignore", "*": 0}


def _raw_mask(seed: int) -> np.ndarray:
    """Mask values 0..11 like CamVid ids, every value present."""
    rng = np.random.default_rng(seed)
    raw = rng.integers(0, 12, size=(H, W)).astype(np.uint8)
    raw.flat[:12] = np.arange(12)
    return raw


@pytest.fixture
def folder(tmp_path: Path, save_image) -> Path:
    for i in range(5):
        rgb = np.full((H, W, 3), 40 * i, dtype=np.uint8)
        save_image(tmp_path / "images" / f"{i:03d}.png", rgb)
        save_image(tmp_path / "masks" / f"{i:03d}.png", _raw_mask(i))
    (tmp_path / "train.txt").write_text("# training images\n000.png\n001\n\n002.jpg\n")
    (tmp_path / "test.txt").write_text("003\n004 some-other-column\n")
    return tmp_path


def test_class_map_maps_values(folder: Path) -> None:
    data = DATASETS.create(
        "folder", root=folder, class_names=["not-free", "free"], class_map=CLASS_MAP,
        free_class="free",
    )  # fmt: skip
    assert isinstance(data, FolderDataset)
    assert len(data) == 5 and data.free_class == 1 and data.num_classes == 2
    for i in range(len(data)):
        image, mask = data[i]
        raw = _raw_mask(i)
        expected = np.where(np.isin(raw, [3, 4]), 1, 0)
        expected[raw == 11] = 255
        np.testing.assert_array_equal(mask.numpy(), expected)
        assert image.shape == (3, H, W)
        assert torch.allclose(image, torch.full_like(image, 40 * i / 255.0))


def test_toml_style_string_keys_and_inferred_class_names(folder: Path) -> None:
    data = FolderDataset(root=folder, class_map={"3": 2, "4": 1, "11": "ignore", "*": 0})
    assert data.class_names == ("class0", "class1", "class2") and data.free_class is None
    mask = data[0][1].numpy()
    raw = _raw_mask(0)
    assert (mask[raw == 3] == 2).all() and (mask[raw == 4] == 1).all()
    assert (mask[raw == 11] == 255).all()


def test_unmapped_values_name_the_file(folder: Path) -> None:
    data = FolderDataset(root=folder, class_names=["a", "b"], class_map={3: 1, 4: 1, 11: "ignore"})
    with pytest.raises(
        DataError, match=r"000\.png.*outside the declared classes: 0, 1, 2, 5"
    ) as err:
        data[0]
    assert "class_map" in (err.value.hint or "")
    identity = FolderDataset(root=folder, class_names=[str(c) for c in range(11)])
    with pytest.raises(DataError, match=r"(?m)\A.*001\.png.*: 11$") as err:
        identity[1]
    # Every mask holds 11: the one error names all five files, the requested one first.
    for i in range(5):
        assert re.search(rf"(?m)^  - .*{i:03d}\.png.*: 11$", str(err.value)) or i == 1
    assert "4 more of the 5 pairs" in str(err.value)
    ok = FolderDataset(root=folder, class_names=[str(c) for c in range(12)])
    assert int(ok[1][1].max()) == 11


def test_split_files(folder: Path) -> None:
    kwargs = {"root": folder, "class_names": ["n", "f"], "class_map": CLASS_MAP}
    splits = {"train": "train.txt", "test": "test.txt"}
    train = FolderDataset("train", split_file=splits, **kwargs)
    test = FolderDataset("test", split_file=splits, **kwargs)
    assert [p.name for p, _ in map(train.files, range(len(train)))] == [
        "000.png",
        "001.png",
        "002.png",
    ]
    assert [train.pairs[i][0] for i in range(3)] == ["000", "001", "002"]
    assert len(test) == 2 and train.splits == ("train", "test")
    templated = FolderDataset("test", split_file="{split}.txt", **kwargs)
    assert [s for s, _, _ in templated.pairs] == ["003", "004"]
    with pytest.raises(ConfigError, match="Unknown split 'val'"):
        FolderDataset("val", split_file=splits, **kwargs)
    (folder / "bad.txt").write_text("000\n777\nmissing_one\n")
    with pytest.raises(
        DataError, match=r"2 names have no image/mask pair in '.*bad\.txt': 777, missing_one"
    ):
        FolderDataset("train", split_file="bad.txt", **kwargs)
    with pytest.raises(DataError, match=r"nothere\.txt.*does not exist"):
        FolderDataset("train", split_file="nothere.txt", **kwargs)


def test_mask_suffix_recursive_and_symlink_loop(tmp_path: Path, save_image) -> None:
    for city in ("a", "b"):
        for i in range(2):
            save_image(tmp_path / "img" / city / f"{i}.jpg", np.zeros((H, W, 3), np.uint8))
            save_image(tmp_path / "gt" / city / f"{i}_mask.png", np.ones((H, W), np.uint8))
    os.symlink("..", tmp_path / "img" / "a" / "loop")  # a directory loop must not hang
    data = FolderDataset(
        root=tmp_path, images_dir="img", masks_dir="gt", class_names=["x", "y"],
        mask_suffix="_mask", recursive=True,
    )  # fmt: skip
    assert [s for s, _, _ in data.pairs] == ["a/0", "a/1", "b/0", "b/1"]
    assert int(data[3][1].min()) == 1
    with pytest.raises(DataError, match="No image/mask pairs"):
        FolderDataset(root=tmp_path, images_dir="img", masks_dir="gt", class_names=["x"])


def test_bad_arguments(folder: Path) -> None:
    with pytest.raises(ConfigError, match="class_names"):
        FolderDataset(root=folder)
    with pytest.raises(ConfigError, match="free_class"):
        FolderDataset(root=folder, class_names=["a", "b"], free_class="road")
    with pytest.raises(ConfigError, match="class_map"):
        FolderDataset(root=folder, class_names=["a", "b"], class_map={3: 5})
    with pytest.raises(ConfigError, match="class_map"):
        FolderDataset(root=folder, class_names=["a", "b"], class_map={"x": 1})
    with pytest.raises(ConfigError, match="images_dir"):
        FolderDataset(root=folder, images_dir="images", masks_dir="images", class_names=["a"])
    with pytest.raises(DataError, match=r"masks directory '.*labels' does not exist"):
        FolderDataset(root=folder, masks_dir="labels", class_names=["a"])


def test_describe_and_resize(folder: Path) -> None:
    data = FolderDataset(root=folder, class_names=["n", "f"], class_map=CLASS_MAP, image_size=8)
    image, mask = data[2]
    assert image.shape == (3, 8, 8) and mask.shape == (8, 8)
    assert set(mask.unique().tolist()) <= {0, 1, 255}
    info = data.describe()
    json.dumps(info)
    assert info["class_map"] == {"3": 1, "4": 1, "11": "ignore", "*": 0}


def test_sixteen_bit_masks_and_default_beyond_keys(tmp_path: Path, save_image) -> None:
    save_image(tmp_path / "images" / "a.png", np.zeros((H, W, 3), np.uint8))
    raw = np.full((H, W), 40000, dtype=np.uint16)
    raw[:4] = 1000
    raw[4:8] = 7
    save_image(tmp_path / "masks" / "a.png", raw)
    data = FolderDataset(root=tmp_path, class_names=["n", "f"], class_map={1000: 1, "*": 0})
    mask = data[0][1].numpy()
    assert (mask[:4] == 1).all() and (mask[4:] == 0).all()
    strict_map = FolderDataset(root=tmp_path, class_names=["n", "f"], class_map={1000: 1, 7: 0})
    with pytest.raises(DataError, match=r"a\.png.*outside the declared classes: 40000"):
        strict_map[0]
