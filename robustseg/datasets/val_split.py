"""A validation split carved from a training split: seeded, by scene where there are scenes.

Datasets without a validation split of their own (``freespace-folder``, a ``folder`` with
only train/test lists) train without early stopping or a best checkpoint. :func:`carve_validation`
holds out a seeded fraction of the training split instead. Where the dataset knows the scene
of each item (:meth:`~robustseg.datasets.SegDataset.item_scenes`: the scene folder of
``freespace-folder``, the sequence of a CamVid frame), whole scenes are held out, so
near-duplicate frames of one scene never land on both sides.

The two parts are :class:`CarvedSplit` views of the dataset; their ``describe()`` records
the fraction, the seed, how the items were grouped and a digest of the held-out indices, so
everything keyed on a dataset description (the bench cache) changes with the split.

Example:
    >>> from robustseg import DATASETS
    >>> data = DATASETS.create("synthetic-indoor", split="train", image_size=16, num_items=10)
    >>> train, val = carve_validation(data, fraction=0.2, seed=0)
    >>> len(train), len(val), val.split
    (8, 2, 'val')
    >>> sorted(train.indices + val.indices) == list(range(10))
    True
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from robustseg.datasets.base import SegDataset
from robustseg.errors import ConfigError
from robustseg.seeding import derive_seed
from robustseg.validation import check_int, unknown_choice

__all__ = ["GROUPINGS", "CarvedSplit", "carve_validation", "holdout_indices"]

logger = logging.getLogger(__name__)

#: How :func:`holdout_indices` groups items: ``auto`` (by scene when there are two scenes or
#: more, else by item), ``scene`` (always by scene) or ``item``.
GROUPINGS = ("auto", "scene", "item")

_VAL_STREAM = 0x7A15


def _check_fraction(fraction: Any) -> float:
    if (
        isinstance(fraction, bool)
        or not isinstance(fraction, int | float)
        or not 0.0 < float(fraction) < 1.0
    ):
        raise ConfigError(
            f"Expected argument `val_fraction` to be a float in (0, 1), but got {fraction!r}"
        )
    return float(fraction)


def _groups(
    num_items: int, scenes: Sequence[str | None] | None, by: str
) -> tuple[list[list[int]], str]:
    """The items grouped for holding out (by scene, an item without one alone, or one each)
    and the grouping used."""
    if by not in GROUPINGS:
        raise unknown_choice("`val_by` grouping", str(by), GROUPINGS)
    if scenes is not None and len(scenes) != num_items:
        raise ConfigError(
            f"Expected one scene per item ({num_items}), but got {len(scenes)} scenes"
        )
    named = {s for s in scenes or () if s is not None}
    if by == "scene" and len(named) < 2:
        raise ConfigError(
            f"Expected at least 2 scenes to hold out a validation split by scene, but the "
            f"split has {len(named)}",
            hint="use val_by='item' (frames of one scene may then be on both sides)",
        )
    if by == "item" or len(named) < 2:
        if by == "auto" and named:
            logger.warning(
                "one scene only: holding out single items for validation (near-duplicate "
                "frames may be on both sides)"
            )
        return [[i] for i in range(num_items)], "item"
    groups: dict[str, list[int]] = {}
    for i, scene in enumerate(scenes or ()):
        groups.setdefault(f"scene:{scene}" if scene is not None else f"item:{i}", []).append(i)
    return list(groups.values()), "scene"


def holdout_indices(
    num_items: int,
    *,
    fraction: float = 0.1,
    seed: int = 0,
    scenes: Sequence[str | None] | None = None,
    by: str = "auto",
) -> tuple[list[int], list[int], str]:
    """Split ``range(num_items)`` into a training and a held-out validation part.

    The groups (scenes, or single items) are put in a seeded random order; the validation
    part is the shortest prefix of that order whose item count is closest to
    ``fraction * num_items``: at least one group, and at least one group left for training.

    Args:
        num_items: the number of items of the training split.
        fraction: the share of items to hold out, in (0, 1).
        seed: the seed of the order of the groups.
        scenes: the scene of each item (``None`` entries: an item of its own), or ``None``.
        by: ``auto``, ``scene`` or ``item`` (see :data:`GROUPINGS`).

    Returns:
        ``(train indices, validation indices, grouping used)``, both lists ascending; the
        grouping is ``"scene"`` or ``"item"``.

    Raises:
        ConfigError: a fraction outside (0, 1), fewer than 2 items (or 2 scenes with
            ``by="scene"``), or an unknown ``by``.
    """
    fraction = _check_fraction(fraction)
    num_items = check_int("num_items", num_items, minimum=0)
    groups, used = _groups(num_items, scenes, by)
    if len(groups) < 2:
        raise ConfigError(
            f"Expected at least 2 items to hold out a validation split, but the training "
            f"split has {num_items}",
            hint="both parts must hold at least one item",
        )
    order = np.random.default_rng(derive_seed(check_int("seed", seed), _VAL_STREAM))
    shuffled = [groups[i] for i in order.permutation(len(groups))]
    counts = np.cumsum([len(g) for g in shuffled])[:-1]  # leave one group for training
    take = int(np.argmin(np.abs(counts - fraction * num_items))) + 1
    val = sorted(i for group in shuffled[:take] for i in group)
    held = set(val)
    return [i for i in range(num_items) if i not in held], val, used


class CarvedSplit(SegDataset):
    """One part of a dataset split in two by :func:`holdout_indices` (a view, nothing copied).

    Item ``i`` is item ``indices[i]`` of ``base``. The classes, ignore index and free class
    are the base's; :meth:`set_epoch`, :meth:`item_sizes` and :meth:`item_scenes` forward to
    it.

    Args:
        base: the dataset the items come from.
        indices: the base's items, in order.
        split: this part's split name (``base.split`` for the training part, ``"val"``).
        carve: what :meth:`describe` records about the split (fraction, seed, grouping).
    """

    def __init__(
        self, base: SegDataset, indices: Sequence[int], split: str, carve: dict[str, Any]
    ) -> None:
        self.splits = (split,)
        super().__init__(
            split, base.class_names, ignore_index=base.ignore_index, free_class=base.free_class
        )
        self.base = base
        self.indices = [int(i) for i in indices]
        self.carve = dict(carve)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Item ``index`` of this part (``base[indices[index]]``)."""
        return self.base[self.indices[index]]

    def set_epoch(self, epoch: int) -> None:
        """Forward the epoch to the base dataset (its augmentation)."""
        super().set_epoch(epoch)
        self.base.set_epoch(epoch)

    def item_sizes(self) -> list[tuple[int, int]] | None:
        """The base's item sizes of this part's items (``None`` if the base does not know)."""
        sizes = self.base.item_sizes()
        return None if sizes is None else [sizes[i] for i in self.indices]

    def item_scenes(self) -> list[str | None] | None:
        """The base's scenes of this part's items (``None`` if the base has none)."""
        scenes = self.base.item_scenes()
        return None if scenes is None else [scenes[i] for i in self.indices]

    def describe(self) -> dict[str, Any]:
        """The base's description, with this part's split, size and how it was carved."""
        return {
            **self.base.describe(),
            "split": self.split,
            "num_items": len(self),
            "carved": self.carve,
        }


def _scenes(dataset: Any) -> list[str | None] | None:
    scenes = getattr(dataset, "item_scenes", None)
    return scenes() if callable(scenes) else None


def carve_validation(
    train_set: SegDataset,
    *,
    fraction: float = 0.1,
    seed: int = 0,
    by: str = "auto",
    val_source: SegDataset | None = None,
) -> tuple[CarvedSplit, CarvedSplit]:
    """Hold out a validation split from ``train_set``: ``(training part, validation part)``.

    Args:
        train_set: the training split (possibly augmented).
        fraction: the share of items held out, in (0, 1); at least one item.
        seed: the seed of the choice (the same seed gives the same parts).
        by: ``auto`` (by scene when the split has 2 scenes or more), ``scene`` or ``item``.
        val_source: the same split without augmentation, which the validation items are
            read from; required when ``train_set`` augments, else ``train_set`` is used.

    Returns:
        The training part (split name ``train_set.split``) and the validation part
        (``"val"``), disjoint, together every item once.

    Raises:
        ConfigError: an invalid fraction, seed or grouping, a split too small to carve, an
            augmented ``train_set`` without ``val_source``, or a ``val_source`` that holds
            other items.
    """
    if val_source is None:
        if getattr(train_set, "augment", False) is not False:
            raise ConfigError(
                "Expected argument `val_source` (the split without augmentation) for an "
                "augmented training split, but got None",
                hint="validation images must not be augmented",
            )
        val_source = train_set
    scenes = _scenes(train_set)
    if len(val_source) != len(train_set) or _scenes(val_source) != scenes:
        raise ConfigError(
            f"Expected `val_source` to hold the items of the training split "
            f"({len(train_set)} items), but it holds {len(val_source)} other items"
        )
    train_idx, val_idx, used = holdout_indices(
        len(train_set), fraction=fraction, seed=seed, scenes=scenes, by=by
    )
    digest = hashlib.sha256(",".join(map(str, val_idx)).encode()).hexdigest()[:16]
    carve = {
        "from": train_set.split,
        "fraction": float(fraction),
        "seed": int(seed),
        "by": used,
        "val_items": len(val_idx),
        "val_digest": digest,
    }
    return (
        CarvedSplit(train_set, train_idx, train_set.split, {**carve, "part": "train"}),
        CarvedSplit(val_source, val_idx, "val", {**carve, "part": "val"}),
    )
