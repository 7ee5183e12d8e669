"""``folder``: any directory of images with a parallel directory of masks.

Images and masks pair by file stem (``0001.jpg`` with ``0001.png``, or with
``0001<mask_suffix>.png``). Mask values map to classes through ``class_map``, for example
``{3: 1, 4: 1, 11: "ignore", "*": 0}`` (road and pavement free, 11 unlabeled, everything else
class 0); without a ``class_map`` mask values must already be class indices or
``ignore_index``. Splits come from list files (``split_file``), one name per line.

Example:
    >>> from robustseg import DATASETS
    >>> data = DATASETS.create(
    ...     "folder", split="train", root="data/site", images_dir="rgb", masks_dir="gt",
    ...     class_names=["not-free", "free"], class_map={1: 1, "*": 0}, free_class="free",
    ...     split_file={"train": "train.txt", "test": "test.txt"},
    ... )  # doctest: +SKIP
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from robustseg.datasets._files import FilePairsDataset, Pairs, find_pairs
from robustseg.datasets._io import (
    IMAGE_EXTENSIONS,
    MASK_EXTENSIONS,
    check_dir,
    display_path,
    unpaired_message,
)
from robustseg.datasets._labels import LabelMapper, parse_class_map
from robustseg.datasets.base import IGNORE_INDEX
from robustseg.datasets.transforms import SegTransform
from robustseg.errors import ConfigError, DataError
from robustseg.registry import DATASETS
from robustseg.validation import parse_bool

__all__ = ["FolderDataset", "read_list_file"]

PathLike = str | os.PathLike[str]
_KNOWN_EXTENSIONS = {*IMAGE_EXTENSIONS, *MASK_EXTENSIONS}


def read_list_file(path: PathLike) -> list[str]:
    """The names listed in a split file: one per line, first whitespace-separated column.

    Blank lines and lines starting with ``#`` are skipped; names keep their order, and a
    known image extension is dropped (``0001.png`` -> ``0001``). Bytes that are not UTF-8
    are kept (``surrogateescape``), so they match non-UTF-8 file names.

    Args:
        path: the list file.

    Returns:
        The stems, in file order, without duplicates.

    Raises:
        DataError: the file cannot be read or names nothing.
    """
    shown = display_path(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise DataError(f"Cannot read split list file '{shown}': {exc.strerror or exc}") from None
    names: list[str] = []
    for line in data.decode("utf-8", errors="surrogateescape").splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        token = line.split()[0].replace("\\", "/")
        stem, ext = os.path.splitext(token)
        name = stem if ext.lower() in _KNOWN_EXTENSIONS else token
        if name not in names:
            names.append(name)
    if not names:
        raise DataError(f"Split list file '{shown}' names no files")
    return names


@DATASETS.register("folder", description="Images and masks in two directories, paired by stem.")
class FolderDataset(FilePairsDataset):
    """A directory of images with a parallel directory of masks (see the module doc).

    Args:
        split: the split's name: a key of ``split_file`` when it is a mapping, otherwise
            ``train``, ``val`` or ``test``.
        root: base directory of the relative paths below (default: the current directory).
        images_dir: the images' directory.
        masks_dir: the masks' directory.
        class_names: one name per class; default ``class0 ..`` sized from ``class_map``.
        class_map: mask value -> class index or ``"ignore"``; key ``"*"`` for all other
            values (digit-string keys, as TOML writes them, are accepted). ``None``: masks
            hold class indices already.
        free_class: the free-space class (index or name), for the safety rates.
        split_file: ``None`` (every split holds all pairs), a list file (``"{split}"`` in it
            is replaced by the split's name), or ``{split: list file}``.
        mask_suffix: the masks' stems are the images' stems plus this (e.g. ``"_mask"``).
        recursive: also pair files in sub-directories (matched by relative path; symbolic
            links to directories are not followed).
        image_size: resize to this size; ``None`` or ``"native"`` keeps each image's size
            (mixed sizes are batched by size).
        augment: train-time augmentation (``True`` or a ``SegTransform``).
        seed: the augmentation seed.
        strict: unpaired files are an error; otherwise skipped with a logged warning.
        ignore_index: the unlabeled value in the output masks.

    Raises:
        ConfigError: invalid arguments (no class names and no class map, a bad class map,
            an unknown free class or split).
        DataError: missing directories or list files, no pairs, unpaired files
            (``strict``), names in a list file without a pair; when loading, corrupt
            files, size mismatches, and mask values outside the classes (naming the file).
    """

    splits: tuple[str, ...] = ("train", "val", "test")

    def __init__(
        self,
        split: str = "train",
        *,
        root: PathLike | None = None,
        images_dir: PathLike = "images",
        masks_dir: PathLike = "masks",
        class_names: Sequence[str] | None = None,
        class_map: Mapping[Any, Any] | None = None,
        free_class: int | str | None = None,
        split_file: PathLike | Mapping[str, PathLike] | None = None,
        mask_suffix: str = "",
        recursive: bool = False,
        image_size: int | Sequence[int] | str | None = None,
        augment: bool | SegTransform = False,
        seed: int = 0,
        strict: bool = True,
        ignore_index: int = IGNORE_INDEX,
    ) -> None:
        if isinstance(split_file, Mapping):
            if not split_file:
                raise ConfigError("Expected argument `split_file` to name at least one split")
            self.splits = tuple(str(k) for k in split_file)
        names, mapper = self._classes(class_names, class_map, ignore_index)
        super().__init__(
            split,
            names,
            image_size=image_size,
            augment=augment,
            seed=seed,
            ignore_index=ignore_index,
            free_class=self._free_class(free_class, names),
        )
        self.class_map = class_map
        self.strict = parse_bool("strict", strict)
        self.mask_suffix = mask_suffix
        self.recursive = parse_bool("recursive", recursive)
        if root is not None:
            check_dir(root, "dataset root")
        base = Path(root) if root is not None else Path()
        images_path, masks_path = base / images_dir, base / masks_dir
        pairs = self._find(images_path, masks_path)
        self.split_file = self._split_file(split_file, split, base)
        if self.split_file is not None:
            pairs = self._listed(pairs, read_list_file(self.split_file), images_path)
        exts = "{" + ",".join(e.lstrip(".") for e in IMAGE_EXTENSIONS) + "}"
        self._set_pairs(
            root if root is not None else Path.cwd(),
            pairs,
            mapper,
            searched=f"'{display_path(images_path)}/{'**/' if self.recursive else ''}*.{exts}' "
            f"with masks in '{display_path(masks_path)}'",
        )

    def _find(self, images_path: Path, masks_path: Path) -> Pairs:
        check_dir(images_path, "images directory")
        check_dir(masks_path, "masks directory")
        if images_path.resolve() == masks_path.resolve() and not self.mask_suffix:
            raise ConfigError(
                f"Expected different `images_dir` and `masks_dir` (or a `mask_suffix`), but "
                f"both are '{display_path(images_path)}'"
            )
        return find_pairs(
            images_path,
            masks_path,
            strict=self.strict,
            recursive=self.recursive,
            mask_suffix=self.mask_suffix,
        )

    def _listed(self, pairs: Pairs, wanted: list[str], images_path: Path) -> Pairs:
        by_stem = {stem: (stem, i, m) for stem, i, m in pairs}
        missing = [n for n in wanted if n not in by_stem]
        if missing:
            raise DataError(
                unpaired_message(missing, "names have no image/mask pair", self.split_file or ""),
                hint=f"names are file stems relative to '{display_path(images_path)}'",
            )
        return [by_stem[n] for n in wanted]

    @classmethod
    def _classes(
        cls, class_names: Sequence[str] | None, class_map: Mapping[Any, Any] | None, ignore: int
    ) -> tuple[tuple[str, ...], LabelMapper]:
        mapping, default = (None, None) if class_map is None else parse_class_map(class_map, ignore)
        names = cls._class_names(class_names, mapping, default, ignore)
        hint = "map every mask value in `class_map` (or add a '*' entry)"
        return names, LabelMapper(len(names), ignore, mapping, default, hint=hint)

    @staticmethod
    def _class_names(
        class_names: Sequence[str] | None,
        mapping: dict[int, int] | None,
        default: int | None,
        ignore_index: int,
    ) -> tuple[str, ...]:
        if class_names is not None:
            if (
                isinstance(class_names, str)
                or not isinstance(class_names, Sequence)
                or not class_names
                or not all(isinstance(n, str) and n for n in class_names)
            ):
                raise ConfigError(
                    f"Expected argument `class_names` to be a non-empty list of names, but got "
                    f"{class_names!r}"
                )
            return tuple(class_names)
        if mapping is None:
            raise ConfigError(
                "Expected argument `class_names` (or a `class_map` to size the classes), "
                "but got neither"
            )
        targets = [v for v in [*mapping.values(), default] if v is not None and v != ignore_index]
        if not targets:
            raise ConfigError("Expected `class_map` to map some value to a class, not only ignore")
        return tuple(f"class{i}" for i in range(max(targets) + 1))

    @staticmethod
    def _free_class(free_class: int | str | None, names: tuple[str, ...]) -> int | None:
        if free_class is None or (isinstance(free_class, int) and not isinstance(free_class, bool)):
            return free_class
        if isinstance(free_class, str) and free_class in names:
            return names.index(free_class)
        raise ConfigError(
            f"Expected argument `free_class` to be a class index or one of {list(names)}, "
            f"but got {free_class!r}"
        )

    @staticmethod
    def _split_file(
        split_file: PathLike | Mapping[str, PathLike] | None, split: str, base: Path
    ) -> Path | None:
        if split_file is None:
            return None
        if isinstance(split_file, Mapping):
            chosen = split_file[split]
        elif isinstance(split_file, str | os.PathLike):
            chosen = split_file
        else:
            raise ConfigError(
                f"Expected argument `split_file` to be a path or {{split: path}}, but got "
                f"{split_file!r}"
            )
        text = os.fspath(chosen)
        if isinstance(text, str):
            text = text.replace("{split}", split)
        path = base / text
        if not path.is_file():
            raise DataError(f"Split list file '{display_path(path)}' does not exist")
        return path

    def describe(self) -> dict[str, Any]:
        """The base description plus the class map, split file and pairing options."""
        class_map = None
        if self.class_map is not None:
            class_map = {str(k): v for k, v in self.class_map.items()}
        return {
            **super().describe(),
            "class_map": class_map,
            "split_file": display_path(self.split_file) if self.split_file else None,
            "mask_suffix": self.mask_suffix,
            "recursive": self.recursive,
            "strict": self.strict,
        }
