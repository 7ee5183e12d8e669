"""``image_size="native"`` (``--image-size native``): every image at its own size."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from robustseg import DATASETS
from robustseg.cli._options import dataset_overrides, parse_image_size
from robustseg.datasets.transforms import NATIVE, parse_size
from robustseg.errors import ConfigError

SIZES = {"a": (24, 32), "b": (32, 24), "c": (40, 40)}


@pytest.fixture
def freespace_root(tmp_path: Path, save_image: Callable[..., Path]) -> Path:
    """One scene whose positive images have three sizes."""
    for name, (h, w) in SIZES.items():
        base = tmp_path / "room" / "positive"
        save_image(base / "images" / f"{name}.png", np.full((h, w, 3), 90, np.uint8))
        label = np.zeros((h, w), np.uint8)
        label[h // 2 :] = 255
        save_image(base / "labels" / f"{name}.png", label)
    return tmp_path


@pytest.mark.parametrize("text", ["native", "NATIVE", " Native "])
def test_native_is_no_resize(text: str) -> None:
    assert parse_size(text) is None
    assert parse_image_size(text) == NATIVE


def test_cli_sizes() -> None:
    assert parse_image_size("48x64") == [48, 64]
    assert dataset_overrides(None, "native", None) == {"image_size": "native"}
    with pytest.raises(ConfigError, match=r"`--image-size` as SIDE or HxW .*or native"):
        parse_image_size("nativ")
    with pytest.raises(ConfigError, match=r"`image_size` to be an int, a pair .* or 'native'"):
        parse_size("full")


def test_freespace_folder_at_native_size(freespace_root: Path) -> None:
    data = DATASETS.create(
        "freespace-folder", split="train", root=freespace_root, image_size="native"
    )
    assert data.item_sizes() == list(SIZES.values())
    assert [tuple(data[i][0].shape[-2:]) for i in range(3)] == list(SIZES.values())
    assert [tuple(data[i][1].shape) for i in range(3)] == list(SIZES.values())
    same = DATASETS.create("freespace-folder", split="train", root=freespace_root)
    assert data.describe() == same.describe()  # native is no size: the same data, same key


def test_native_size_with_augmentation_keeps_each_size(freespace_root: Path) -> None:
    data = DATASETS.create(
        "freespace-folder", split="train", root=freespace_root, image_size="native", augment=True
    )
    assert data.item_sizes() == [tuple(data[i][0].shape[-2:]) for i in range(3)]


def test_rendered_data_has_no_native_size() -> None:
    with pytest.raises(ConfigError, match="for synthetic-indoor, but got 'native'"):
        DATASETS.create("synthetic-indoor", split="train", image_size="native")
    assert (
        DATASETS.create("synthetic-indoor", image_size=16, num_items=2).item_sizes()
        == [(16, 16)] * 2
    )


def test_camvid_native_sizes_from_headers(camvid: Path) -> None:
    data = DATASETS.create("camvid", split="val", root=camvid, image_size="native")
    sizes = data.item_sizes()
    assert sizes is not None and len(sizes) == len(data)
    assert sizes[0] == tuple(data[0][0].shape[-2:])
