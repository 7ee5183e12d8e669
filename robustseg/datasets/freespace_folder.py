"""``freespace-folder``: free-space data in the layout of the paper (An et al.).

Layout::

    <root>/<scene>/positive/images/*.jpg      <root>/<scene>/positive/labels/*.png
    <root>/<scene>/challenging/images/*.jpg   <root>/<scene>/challenging/labels/*.png

``positive`` (free path ahead) is the ``train`` split, ``challenging`` (obstacles, people) the
``test`` split. Images may be ``.jpg``, ``.jpeg`` or ``.png`` (and the other formats of
:mod:`robustseg.datasets._io`); labels may have any image extension and pair with images
by file stem within a scene.

Labels must be exactly 0 (not free, class 0) and 255 (free space, class 1). Any other value
(typically the grey fringes of labels saved as JPEG) is a ``DataError`` naming the file and
the values, unless ``threshold=True``, which binarises labels at 128 (``>= 128`` is free;
colour labels are thresholded on their luminance).
"""

from __future__ import annotations

import fnmatch
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robustseg.datasets._files import FilePairsDataset, Pairs, find_pairs
from robustseg.datasets._io import check_dir, display_path
from robustseg.datasets._labels import LabelMapper
from robustseg.datasets._pipeline import FREE_SPACE
from robustseg.datasets.transforms import SegTransform
from robustseg.errors import ConfigError, DataError
from robustseg.registry import DATASETS
from robustseg.validation import parse_bool

__all__ = ["FreeSpaceFolder"]

SPLIT_DIRS = {"train": "positive", "test": "challenging"}


def _binarise(raw: np.ndarray, path: Path) -> np.ndarray:
    return (raw >= 128).astype(np.int64)


@DATASETS.register(
    "freespace-folder",
    description="The paper's layout <root>/<scene>/{positive,challenging}/{images,labels}.",
)
class FreeSpaceFolder(FilePairsDataset):
    """Binary free-space data in the paper's folder layout (see the module doc).

    Args:
        split: ``train`` (the ``positive`` folders) or ``test`` (``challenging``).
        root: the directory holding the scene folders.
        scenes: which scenes: ``None`` for all, a name or fnmatch glob (``"lab*"``), or a
            list of names / globs. A scene is a direct sub-directory of ``root`` holding a
            ``positive`` or ``challenging`` folder.
        threshold: binarise labels at 128 instead of requiring exactly 0/255.
        strict: images without a label (or labels without an image) are an error;
            otherwise they are skipped with a logged warning.
        image_size: resize to this size (int or ``(H, W)``); ``None`` or ``"native"`` keeps
            each image's size (mixed sizes are batched by size).
        augment: train-time augmentation (``True`` or a ``SegTransform``).
        seed: the augmentation seed.

    Raises:
        DataError: the root is missing, a requested scene does not exist, no pairs were
            found, or files are unpaired (``strict``); when loading, a corrupt file, a size
            mismatch or label values other than 0/255 (naming the file).
        ConfigError: an invalid argument.

    Example:
        >>> from robustseg import DATASETS
        >>> data = DATASETS.create("freespace-folder", split="train", root="data/indoor",
        ...                        scenes="lab*", image_size=224)  # doctest: +SKIP
    """

    splits = ("train", "test")

    def __init__(
        self,
        split: str = "train",
        *,
        root: str | os.PathLike[str],
        scenes: str | Sequence[str] | None = None,
        threshold: bool = False,
        strict: bool = True,
        image_size: int | Sequence[int] | str | None = None,
        augment: bool | SegTransform = False,
        seed: int = 0,
    ) -> None:
        super().__init__(split, image_size=image_size, augment=augment, seed=seed, **FREE_SPACE)
        self.threshold = parse_bool("threshold", threshold)
        self.strict = parse_bool("strict", strict)
        root_dir = check_dir(root, "dataset root")
        self.scenes = self._select(self._scenes(root_dir), scenes)
        split_dir = SPLIT_DIRS[split]
        mapper: Any = _binarise
        if self.threshold:
            self._colour_masks_to_gray = True  # RGB JPEG labels: threshold their luminance
        else:
            mapper = LabelMapper(
                2,
                self.ignore_index,
                {0: 0, 255: 1},
                hint="labels must be 0 (not free) or 255 (free); pass threshold=True to "
                "binarise at 128",
            )
        self._set_pairs(
            root,
            self._find(root_dir, split_dir),
            mapper,
            searched=f"'<scene>/{split_dir}/images/*' with labels in '<scene>/{split_dir}/labels/' "
            f"for scenes {', '.join(display_path(s) for s in self.scenes)}",
        )

    def _find(self, root_dir: Path, split_dir: str) -> Pairs:
        pairs: Pairs = []
        for scene in self.scenes:
            base = root_dir / scene / split_dir
            if base.is_dir():
                found = find_pairs(
                    base / "images",
                    base / "labels",
                    strict=self.strict,
                    what=("images directory", "labels directory"),
                )
                pairs += [(f"{scene}/{stem}", image, label) for stem, image, label in found]
        return pairs

    @staticmethod
    def _scenes(root: Path) -> list[str]:
        names = []
        for entry in sorted(os.scandir(root), key=lambda e: os.fsencode(e.name)):
            if entry.name.startswith("."):
                continue
            try:
                if not entry.is_dir():
                    continue
            except OSError:  # a link loop or broken link is no scene
                continue
            if any((Path(entry.path) / d).is_dir() for d in SPLIT_DIRS.values()):
                names.append(entry.name)
        if not names:
            raise DataError(
                f"No scene folders found under '{display_path(root)}'",
                hint="expected <root>/<scene>/positive/images and "
                "<root>/<scene>/challenging/images",
            )
        return names

    @staticmethod
    def _select(available: list[str], scenes: str | Sequence[str] | None) -> list[str]:
        if scenes is None:
            return available
        if isinstance(scenes, str):
            patterns = [scenes]
        elif isinstance(scenes, Sequence) and all(isinstance(s, str) for s in scenes):
            patterns = list(scenes)
        else:
            raise ConfigError(
                f"Expected argument `scenes` to be a name, a glob or a list of them, but got "
                f"{scenes!r}"
            )
        if not patterns:
            raise ConfigError("Expected argument `scenes` to name at least one scene, got []")
        chosen: list[str] = []
        for pattern in patterns:
            matches = [s for s in available if s == pattern or fnmatch.fnmatchcase(s, pattern)]
            if not matches:
                raise DataError(
                    f"Scene '{display_path(pattern)}' not found",
                    hint=f"available scenes: {', '.join(display_path(s) for s in available)}",
                )
            chosen += [m for m in matches if m not in chosen]
        return [s for s in available if s in chosen]  # the root's sorted order

    def describe(self) -> dict[str, Any]:
        """The base description plus scenes, threshold and strictness."""
        return {
            **super().describe(),
            "scenes": [display_path(s) for s in self.scenes],
            "threshold": self.threshold,
            "strict": self.strict,
        }
