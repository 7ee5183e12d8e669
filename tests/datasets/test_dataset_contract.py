"""The SegDataset contract (robustseg.testing.contract_datasets), checked for every
registered dataset (built-ins and plugins).

Built-ins are built on small real files written here (synthetic-indoor renders its own);
a plugin dataset is built as the contract builds it (``tiny_files`` or ``tiny_kwargs``). A
built-in that is missing from ``DATASETS`` fails these tests: it is never skipped.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from robustseg import DATASETS
from robustseg.datasets import SegDataset
from robustseg.testing.contract_datasets import *  # noqa: F403  (the contract's tests)
from robustseg.testing.contract_datasets import H, W, dataset_arguments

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
    """Built-ins on the small files written here; a plugin as the contract builds it."""
    name = request.param
    if name in BUILDERS:
        kwargs = BUILDERS[name](tmp_path / "root")
    else:
        kwargs = dataset_arguments(name, tmp_path / "root")
    built: SegDataset = DATASETS.create(name, split="train", image_size=(H, W), **kwargs)
    built._contract_name = name  # type: ignore[attr-defined]
    built._contract_kwargs = kwargs  # type: ignore[attr-defined]
    return built
