"""Private base of the file-based datasets: a sorted list of (image, mask) file pairs."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robustseg.datasets import _io
from robustseg.datasets._pipeline import PipelineDataset
from robustseg.errors import DataError
from robustseg.validation import check_positive_int

__all__ = ["FilePairsDataset", "MaskMapper", "find_pairs"]

logger = logging.getLogger(__name__)

MaskMapper = Callable[[np.ndarray, Path], np.ndarray]
Pairs = list[tuple[str, Path, Path]]


def find_pairs(
    images_dir: Path,
    masks_dir: Path,
    *,
    strict: bool,
    recursive: bool = False,
    mask_suffix: str = "",
    what: tuple[str, str] = ("images directory", "masks directory"),
) -> Pairs:
    """Image/mask pairs of two directories, paired by stem (as ``_io.pair_files`` pairs).

    When both are one directory, the masks are the files whose stem ends with
    ``mask_suffix`` and the images are the others.

    Args:
        images_dir: the images' directory.
        masks_dir: the masks' directory.
        strict: unpaired or inaccessible files are an error; otherwise skipped.
        recursive: also pair files in sub-directories.
        mask_suffix: a mask's stem is its image's stem plus this.
        what: how messages name the two directories.

    Returns:
        ``[(stem, image path, mask path)]`` in sorted stem order.

    Raises:
        DataError: a missing directory, or (``strict``) unpaired or inaccessible files.
    """
    _io.check_dir(images_dir, what[0])
    _io.check_dir(masks_dir, what[1])
    images = _io.list_files(images_dir, _io.IMAGE_EXTENSIONS, recursive=recursive, strict=strict)
    masks = _io.list_files(masks_dir, _io.MASK_EXTENSIONS, recursive=recursive, strict=strict)
    if images_dir.resolve() == masks_dir.resolve():
        masks = {s: p for s, p in masks.items() if s.endswith(mask_suffix)}
        images = {s: p for s, p in images.items() if not s.endswith(mask_suffix)}
    return _io.pair_files(
        images,
        masks,
        images_dir=images_dir,
        masks_dir=masks_dir,
        strict=strict,
        mask_suffix=mask_suffix,
    )


class FilePairsDataset(PipelineDataset):
    """A split made of image/mask file pairs; subclasses find the pairs and map the masks.

    Subclasses call ``PipelineDataset.__init__`` (through ``super().__init__``) and then
    :meth:`_set_pairs`. Pairing and the root are checked at construction; file contents
    when an item is loaded, or all at once with :meth:`check_files`. When an item's files
    are bad, the error lists every bad file of the split (up to a limit), so one run
    reports all of them instead of stopping at the first.
    """

    root: Path
    pairs: Pairs
    _mapper: MaskMapper
    _colour_masks_to_gray = False
    _sizes: list[tuple[int, int]] | None = None

    def _set_pairs(
        self,
        root: str | os.PathLike[str],
        pairs: Sequence[tuple[str, Path, Path]],
        mapper: MaskMapper,
        *,
        searched: str,
    ) -> None:
        self.root = Path(root)
        if not pairs:
            raise DataError(
                f"No image/mask pairs found for split '{self.split}' under "
                f"'{_io.display_path(self.root)}'; searched {searched}",
            )
        self.pairs = list(pairs)
        self._mapper = mapper

    def __len__(self) -> int:
        return len(self.pairs)

    def files(self, index: int) -> tuple[Path, Path]:
        """The ``(image, mask)`` files of item ``index``.

        Raises:
            IndexError: out of range.
        """
        _, image, mask = self.pairs[self._index(index)]
        return image, mask

    def _native_sizes(self) -> list[tuple[int, int]]:
        """Each image's ``(H, W)`` from its file header (cached; a bad header loads the item,
        whose error names the file)."""
        cached = self._sizes
        if cached is None:
            cached = [self._header_size(i) for i in range(len(self.pairs))]
            self._sizes = cached
        return list(cached)

    def _header_size(self, index: int) -> tuple[int, int]:
        size = _io.image_size(self.pairs[index][1])
        if size is None:
            height, width = self._load(index)[0].shape[:2]  # raises the item's DataError
            return int(height), int(width)
        return size

    @staticmethod
    def _scene_of(stem: str) -> str | None:
        """The scene of the item with this stem: the folder it is in (``None`` at the top)."""
        folder, sep, _ = stem.rpartition("/")
        return folder if sep else None

    def item_scenes(self) -> list[str | None] | None:
        """Each item's scene (see ``_scene_of``), or ``None`` when no item has one."""
        scenes = [self._scene_of(stem) for stem, _, _ in self.pairs]
        return scenes if any(s is not None for s in scenes) else None

    def _load_pair(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        _, image_path, mask_path = self.pairs[index]
        image = _io.load_image(image_path)
        raw = _io.load_mask(mask_path, colour_to_gray=self._colour_masks_to_gray)
        _io.check_same_size(image, raw, image_path, mask_path)
        return image, self._mapper(raw, mask_path)

    def _load(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        try:
            return self._load_pair(index)
        except DataError as exc:
            raise self._bad_files_error(exc, index) from None

    def _problems(self, skip: int = -1) -> list[DataError]:
        problems = []
        for index in range(len(self.pairs)):
            if index == skip:
                continue
            try:
                self._load_pair(index)
            except DataError as exc:
                problems.append(exc)
        return problems

    def _bad_files_error(self, first: DataError, index: int) -> DataError:
        """``first`` (the error of item ``index``) followed by every other bad pair."""
        logger.info("%s; reading the other pairs of the split for more bad files", first.message)
        others = self._problems(skip=index)
        if not others:
            return first
        where = f"split '{self.split}' under '{_io.display_path(self.root)}'"
        total = len(self.pairs)
        header = f"{first.message}\n{len(others)} more of the {total} pairs of {where} are bad:"
        listed = _io.problem_list([p.message for p in others], header=header)
        return DataError(listed, hint=first.hint)

    def check_files(self, *, limit: int = _io.MAX_PROBLEMS) -> None:
        """Read every image and mask of the split once; report every bad one in one error.

        Args:
            limit: how many bad files the message lists before ``... and N more``.

        Raises:
            DataError: some files are unreadable, of mismatched sizes or hold mask values
                outside the classes; the message names each of them.
        """
        check_positive_int(limit, "limit")
        problems = self._problems()
        if len(problems) == 1:
            raise problems[0]
        if problems:
            where = f"split '{self.split}' under '{_io.display_path(self.root)}'"
            header = f"{len(problems)} of the {len(self.pairs)} pairs of {where} are bad:"
            listed = _io.problem_list([p.message for p in problems], limit=limit, header=header)
            raise DataError(listed, hint=problems[0].hint)

    def describe(self) -> dict[str, Any]:
        """The base description plus the root and a digest of the paired file names."""
        return {
            **super().describe(),
            "root": _io.display_path(os.path.abspath(self.root)),
            "files_digest": _io.files_digest(
                f"{stem}\0{_io.display_path(i.name)}\0{_io.display_path(m.name)}"
                for stem, i, m in self.pairs
            ),
        }
