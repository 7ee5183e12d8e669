"""The SegDataset contract, checked for every registered dataset (built-ins and plugins).

Built-ins are built on small real files written here (synthetic-indoor renders its own);
a plugin dataset is built from its factory's ``tiny_kwargs``. A built-in that is missing
from ``DATASETS`` fails these tests: it is never skipped.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image

from robustseg import DATASETS
from robustseg.datasets import SegDataset

H, W = 12, 16
BUILTIN = ("camvid", "folder", "freespace-folder", "synthetic-indoor")


def _pairs(images: Path, masks: Path, values: tuple[int, int], n: int = 3) -> None:
    images.mkdir(parents=True, exist_ok=True)
    masks.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        Image.fromarray(np.full((H, W, 3), 40 * (i + 1), np.uint8)).save(images / f"{i:03d}.png")
        mask = np.full((H, W), values[0], np.uint8)
        mask[:, W // 2 :] = values[1]
        Image.fromarray(mask).save(masks / f"{i:03d}.png")


def _camvid(root: Path) -> dict[str, Any]:
    _pairs(root / "train" / "images", root / "train" / "labels", (3, 11))
    return {"root": root}


def _folder(root: Path) -> dict[str, Any]:
    _pairs(root / "images", root / "masks", (0, 1))
    return {"root": root, "class_names": ["a", "b"]}


def _freespace(root: Path) -> dict[str, Any]:
    _pairs(root / "lab" / "positive" / "images", root / "lab" / "positive" / "labels", (0, 255))
    return {"root": root}


BUILDERS: dict[str, Callable[[Path], dict[str, Any]]] = {
    "camvid": _camvid,
    "folder": _folder,
    "freespace-folder": _freespace,
    "synthetic-indoor": lambda _root: {"num_items": 3},
}
NAMES = sorted({*BUILTIN, *DATASETS.list()})


def test_builtin_datasets_are_registered() -> None:
    missing = [name for name in BUILTIN if name not in DATASETS.list()]
    assert not missing, f"built-in datasets missing from DATASETS: {missing}"
    assert set(BUILTIN) <= set(BUILDERS)


@pytest.fixture(params=NAMES)
def dataset(request: pytest.FixtureRequest, tmp_path: Path) -> SegDataset:
    name = request.param
    if name in BUILDERS:
        kwargs = BUILDERS[name](tmp_path / "root")
    else:  # a plugin: it says how to build a small copy
        kwargs = getattr(DATASETS.get(name), "tiny_kwargs", None)
        if kwargs is None:
            pytest.skip(f"plugin dataset {name} has no tiny_kwargs")
    return DATASETS.create(name, split="train", image_size=(H, W), **kwargs)


def test_items_follow_the_contract(dataset: SegDataset) -> None:
    assert len(dataset) >= 1 and dataset.split == "train"
    assert dataset.num_classes == len(dataset.class_names) >= 2
    image, mask = dataset[0]
    assert image.shape == (3, H, W) and image.dtype == torch.float32
    assert 0.0 <= float(image.min()) <= float(image.max()) <= 1.0
    assert mask.shape == (H, W) and mask.dtype == torch.int64
    valid = (mask < dataset.num_classes) | (mask == dataset.ignore_index)
    assert bool(valid.all()) and int(mask.min()) >= 0
    again_image, again_mask = dataset[0]
    assert torch.equal(image, again_image) and torch.equal(mask, again_mask)
    assert torch.equal(dataset[-1][0], dataset[len(dataset) - 1][0])
    with pytest.raises(IndexError):
        dataset[len(dataset)]


def test_describe_is_json_and_names_the_split(dataset: SegDataset) -> None:
    described = dataset.describe()
    assert described["split"] == "train" and described["num_items"] == len(dataset)
    json.dumps(described, allow_nan=False)


def test_free_class_is_a_class(dataset: SegDataset) -> None:
    if dataset.free_class is not None:
        assert 0 <= dataset.free_class < dataset.num_classes
