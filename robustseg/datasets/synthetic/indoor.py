"""``synthetic-indoor``: procedurally rendered indoor scenes with free-space masks (built in).

The default data of robustseg, needing no download: corridors and rooms ray cast in numpy
from a robot's camera (height 0.35-1.3 m, random field of view, pitch and yaw), with
textured floors (tiles, wood, carpet, linoleum, checkerboard), painted / panelled / brick /
tiled walls, doors, open doorways, ceiling lamps, windows, rugs and floor lines; lighting
with falloff, glossy highlights, contact shadows, fog, exposure, colour casts, vignetting,
sensor noise and occasional blur; and obstacles on the floor with correct perspective scale
and occlusion: boxes, cabinets and shelves, tables and chairs on thin legs, bins, plants,
low thresholds and people.

Masks are binary: class 1 ("free") is visible floor not occluded by anything, class 0
("obstacle") is everything else (walls, ceiling, obstacles, people). Floor seen between a
table's legs is free: it is visible floor.

Splits follow the paper's protocol: ``train`` holds "positive" scenes (the robot's path
ahead clear; at most a few obstacles, off the path), ``test`` holds "challenging" scenes
(obstacles and people in the way), ``val`` holds positive scenes from a separate random
stream (disjoint from ``train``).

Example:
    >>> from robustseg import DATASETS
    >>> data = DATASETS.create("synthetic-indoor", split="test", num_items=4, image_size=64)
    >>> image, mask = data[0]
    >>> tuple(image.shape), image.dtype, tuple(mask.shape), sorted(mask.unique().tolist())
    ((3, 64, 64), torch.float32, (64, 64), [0, 1])
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from robustseg.datasets._pipeline import FREE_SPACE, PipelineDataset
from robustseg.datasets.synthetic._indoor_scene import SceneInfo, render_indoor_scene
from robustseg.datasets.transforms import SegTransform, parse_size
from robustseg.errors import ConfigError
from robustseg.registry import DATASETS
from robustseg.validation import parse_bool

__all__ = ["SceneInfo", "SyntheticIndoor"]

_SCENE_STREAM = 0x1D00
_SPLIT_STREAMS = {"train": 1, "val": 2, "test": 3}


@DATASETS.register(
    "synthetic-indoor",
    description="Procedurally rendered indoor corridors/rooms with free-space masks (built in).",
)
class SyntheticIndoor(PipelineDataset):
    """Procedurally rendered indoor scenes with binary free-space masks.

    Item ``i`` of a split is a pure function of ``(seed, split, i)``: the same item twice
    gives identical tensors and another seed gives other scenes. Scenes are rendered at
    ``image_size`` directly (any resolution), so no resizing is involved; ``augment`` adds
    the train-time augmentation on top.

    Args:
        split: ``train`` (positive scenes), ``val`` (positive, held out) or ``test``
            (challenging scenes).
        num_items: the split's length; default 256 / 64 / 128 for train / val / test.
        image_size: the rendered size, int or ``(H, W)`` (default 128).
        augment: train-time augmentation (``True`` for the default flip / scaled crop /
            colour jitter, or a ``SegTransform``).
        seed: selects the scenes (and seeds the augmentation).
        cache: keep rendered items in memory (augmentation is still applied per access).

    Raises:
        ConfigError: an unknown split or invalid argument.

    Attributes:
        GENERATOR_VERSION: bumped whenever the renderer's output changes (part of
            :meth:`describe`, hence of cache keys).
    """

    splits = ("train", "val", "test")
    DEFAULT_NUM_ITEMS: ClassVar[dict[str, int]] = {"train": 256, "val": 64, "test": 128}
    GENERATOR_VERSION: ClassVar[int] = 1

    def __init__(
        self,
        split: str = "train",
        *,
        num_items: int | None = None,
        image_size: int | Sequence[int] | str = 128,
        augment: bool | SegTransform = False,
        seed: int = 0,
        cache: bool = False,
    ) -> None:
        if parse_size(image_size) is None:  # None or "native": rendered scenes have no size
            raise ConfigError(
                "Expected argument `image_size` to be an int or (H, W) for synthetic-indoor, "
                f"but got {image_size!r}",
                hint="scenes are rendered at this size",
            )
        super().__init__(split, image_size=image_size, augment=augment, seed=seed, **FREE_SPACE)
        if num_items is None:
            num_items = self.DEFAULT_NUM_ITEMS[split]
        if isinstance(num_items, bool) or not isinstance(num_items, int) or num_items < 1:
            raise ConfigError(
                f"Expected argument `num_items` to be an int >= 1, but got {num_items!r}"
            )
        self.num_items = num_items
        self.challenging = split == "test"
        self.cache = parse_bool("cache", cache)
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return self.num_items

    def _scene_rng(self, index: int) -> np.random.Generator:
        stream = _SPLIT_STREAMS[self.split]
        return np.random.default_rng([_SCENE_STREAM, self.seed & 0xFFFFFFFF, stream, index])

    def _render(self, index: int) -> tuple[np.ndarray, np.ndarray, SceneInfo]:
        height, width = self.image_size or (128, 128)
        return render_indoor_scene(
            self._scene_rng(index), height, width, challenging=self.challenging
        )

    def _load(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        if index in self._cache:
            return self._cache[index]
        image, mask, _ = self._render(index)
        if self.cache:
            self._cache[index] = (image, mask)
        return image, mask

    def scene_info(self, index: int) -> SceneInfo:
        """What scene ``index`` contains (layout, obstacle kinds, how many in the path).

        Raises:
            IndexError: out of range.
        """
        return self._render(self._index(index))[2]

    def describe(self) -> dict[str, Any]:
        """The base description plus ``num_items`` and the generator version."""
        return {
            **super().describe(),
            "generator": f"synthetic-indoor/{self.GENERATOR_VERSION}",
            "challenging": self.challenging,
        }
