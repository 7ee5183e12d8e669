"""The dataset contract, checked for every selected entry of ``DATASETS``.

An entry is created as ``DATASETS.create(name, split="train", image_size=(12, 16),
**arguments)``, its arguments from the factory's ``tiny_files(folder)`` (which writes small
files into ``folder`` and returns the arguments) or else its ``tiny_kwargs`` dict; an entry
with neither is skipped. The split then follows :class:`~robustseg.datasets.SegDataset`:

- ``splits`` names the splits, ``"train"`` among them; ``split`` is the one built, and an
  unknown split is a ``ConfigError``;
- ``len(dataset) >= 1``; ``dataset[i]`` is ``(image, mask)``: ``image`` float32
  ``[3, H, W]`` in [0, 1] at ``image_size``, ``mask`` int64 ``[H, W]`` with values in
  ``0 .. num_classes - 1`` or ``ignore_index``; the same index gives the same item;
  negative indices count from the end (``dataset[-1]`` is ``dataset[len - 1]``) and
  ``dataset[len]`` raises ``IndexError``;
- ``num_classes == len(class_names) >= 2``; ``ignore_index`` is an int; ``free_class`` is
  ``None`` or a class index;
- ``describe()`` is JSON and holds ``split`` and ``num_items == len(dataset)``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from robustseg import DATASETS
from robustseg.datasets import SegDataset
from robustseg.errors import ConfigError
from robustseg.testing.expect import expect
from robustseg.testing.selection import contract_names

__all__ = [
    "DATASET_NAMES",
    "H",
    "W",
    "dataset",
    "dataset_arguments",
    "test_dataset_describe_is_json_and_names_the_split",
    "test_dataset_free_class_is_a_class",
    "test_dataset_items_follow_the_contract",
    "test_dataset_unknown_split_is_refused",
]

#: The image size the contract builds datasets at.
H, W = 12, 16
DATASET_NAMES = contract_names("datasets")


def dataset_arguments(name: str, folder: Path) -> dict[str, Any]:
    """The arguments a small copy of ``name`` is built with (see the module docstring).

    Raises:
        pytest.skip.Exception: the entry has neither ``tiny_files`` nor ``tiny_kwargs``.
    """
    factory = DATASETS.get(name)
    make_files = getattr(factory, "tiny_files", None)
    if callable(make_files):
        return dict(make_files(folder))
    kwargs = getattr(factory, "tiny_kwargs", None)
    if kwargs is None:
        pytest.skip(f"dataset '{name}' has no tiny_files or tiny_kwargs")
    return dict(kwargs)


@pytest.fixture(params=DATASET_NAMES)
def dataset(request: pytest.FixtureRequest, tmp_path: Path) -> SegDataset:
    """The train split of each selected dataset, built small."""
    kwargs = dataset_arguments(request.param, tmp_path / "root")
    built: SegDataset = DATASETS.create(request.param, split="train", image_size=(H, W), **kwargs)
    built._contract_name = request.param  # type: ignore[attr-defined]
    built._contract_kwargs = kwargs  # type: ignore[attr-defined]
    return built


def _name(dataset: SegDataset) -> str:
    return repr(getattr(dataset, "_contract_name", type(dataset).__name__))


def test_dataset_items_follow_the_contract(dataset: SegDataset) -> None:
    who = _name(dataset)
    expect(len(dataset) >= 1, f"{who} is empty")
    expect(dataset.split == "train", f"{who}.split is {dataset.split!r}, not 'train'")
    expect("train" in dataset.splits, f"{who}.splits {dataset.splits} lacks 'train'")
    expect(
        dataset.num_classes == len(dataset.class_names) >= 2,
        f"{who}: num_classes {dataset.num_classes} with class_names {dataset.class_names}",
    )
    expect(isinstance(dataset.ignore_index, int), f"{who}.ignore_index is no int")
    image, mask = dataset[0]
    expect(
        image.shape == (3, H, W) and image.dtype == torch.float32,
        f"{who}: image {tuple(image.shape)} {image.dtype}, expected (3, {H}, {W}) float32",
    )
    expect(0.0 <= float(image.min()) <= float(image.max()) <= 1.0, f"{who}: image not in [0, 1]")
    expect(
        mask.shape == (H, W) and mask.dtype == torch.int64,
        f"{who}: mask {tuple(mask.shape)} {mask.dtype}, expected ({H}, {W}) int64",
    )
    valid = (mask < dataset.num_classes) | (mask == dataset.ignore_index)
    expect(bool(valid.all()) and int(mask.min()) >= 0, f"{who}: mask values outside the classes")
    again_image, again_mask = dataset[0]
    expect(
        torch.equal(image, again_image) and torch.equal(mask, again_mask),
        f"{who}: one index gave two items",
    )
    expect(
        torch.equal(dataset[-1][0], dataset[len(dataset) - 1][0]),
        f"{who}: dataset[-1] is not the last item",
    )
    with pytest.raises(IndexError):
        dataset[len(dataset)]


def test_dataset_unknown_split_is_refused(dataset: SegDataset) -> None:
    name = getattr(dataset, "_contract_name", None)
    if name is None:
        pytest.skip("built outside the contract's fixture")
    with pytest.raises(ConfigError, match="split"):
        DATASETS.create(
            name,
            split="no-such-split",
            image_size=(H, W),
            **getattr(dataset, "_contract_kwargs", {}),
        )


def test_dataset_describe_is_json_and_names_the_split(dataset: SegDataset) -> None:
    described = dataset.describe()
    expect(
        described["split"] == "train" and described["num_items"] == len(dataset),
        f"{_name(dataset)}.describe() lacks the split or num_items: {described}",
    )
    json.dumps(described, allow_nan=False)


def test_dataset_free_class_is_a_class(dataset: SegDataset) -> None:
    if dataset.free_class is not None:
        expect(
            0 <= dataset.free_class < dataset.num_classes,
            f"{_name(dataset)}.free_class {dataset.free_class} is no class index",
        )
