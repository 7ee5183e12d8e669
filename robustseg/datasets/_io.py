"""Private I/O plumbing of the file-based datasets: reading images and masks, finding pairs.

Everything here raises :class:`~robustseg.errors.DataError` naming the file at fault. File
names are shown with :func:`display_path`, so names that are not valid UTF-8 never crash a
message (their raw bytes appear as ``\\xNN`` escapes).

Image handling (:func:`load_image`), documented once for every dataset:

- ``RGB`` is kept; ``RGBA`` / ``LA`` / ``PA``: the alpha channel is dropped (not composited);
- ``L`` and ``1`` (grayscale, bilevel) are replicated to three channels; ``P`` (palette)
  is expanded through its palette; ``CMYK``, ``YCbCr``, ``LAB``, ``HSV`` are converted by PIL;
- 16-bit grayscale (``I;16``, ``I;16B``, ``I;16L`` and 32-bit ``I``) is scaled to [0, 1] by
  65535 (values above are clipped); ``F`` (float) is taken as already in [0, 1] and clipped;
- EXIF orientation is not applied (masks rarely carry it, so it would break the pairing).

Mask handling (:func:`load_mask`): values are read without colour conversion: ``L``;
``P`` gives the palette *indices*; ``I;16*`` and ``I`` give the raw integers; ``1`` gives
0/255 (as PIL's ``L`` conversion does); ``LA`` / ``PA`` keep their first band; an ``RGB`` /
``RGBA`` mask is accepted only when its three colour channels are equal; other modes are a
``DataError``.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robustseg.errors import DataError

__all__ = [
    "IMAGE_EXTENSIONS",
    "MASK_EXTENSIONS",
    "MAX_PROBLEMS",
    "check_dir",
    "check_same_size",
    "display_path",
    "files_digest",
    "image_size",
    "list_files",
    "load_image",
    "load_mask",
    "pair_files",
    "problem_list",
    "unpaired_message",
]

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm")
MASK_EXTENSIONS = (".png", ".bmp", ".tif", ".tiff", ".gif", ".pgm", ".ppm", ".jpg", ".jpeg")

_GRAY16_MODES = ("I;16", "I;16L", "I;16B", "I;16N")
_MAX_LISTED = 5
#: How many bad files one error lists before ``... and N more``.
MAX_PROBLEMS = 20


def display_path(path: str | os.PathLike[str] | os.PathLike[bytes] | bytes) -> str:
    """A printable form of ``path``: undecodable bytes of non-UTF-8 names become ``\\xNN``."""
    raw = os.fsencode(path)
    return raw.decode("utf-8", errors="backslashreplace")


def check_dir(path: str | os.PathLike[str], what: str) -> Path:
    """Check that ``path`` is an existing directory.

    Args:
        path: the directory.
        what: what it is, for the message (e.g. ``"dataset root"``).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DataError: it does not exist or is not a directory.
    """
    result = Path(path)
    if not result.exists():
        raise DataError(f"The {what} '{display_path(result)}' does not exist")
    if not result.is_dir():
        raise DataError(f"The {what} '{display_path(result)}' is not a directory")
    return result


def _open(path: Path, kind: str) -> Any:
    from PIL import Image

    shown = display_path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise DataError(f"Cannot read {kind} file '{shown}': {exc.strerror or exc}") from None
    if size == 0:
        raise DataError(f"Cannot read {kind} file '{shown}': the file is empty (0 bytes)")
    try:
        img = Image.open(path)
        img.load()
    except Image.UnidentifiedImageError:
        raise DataError(
            f"Cannot read {kind} file '{shown}': not an image format PIL can identify",
            hint="the file is corrupt or not an image",
        ) from None
    except Exception as exc:  # PIL raises OSError, SyntaxError, ValueError, struct.error ...
        raise DataError(
            f"Cannot read {kind} file '{shown}': {type(exc).__name__}: {exc}",
            hint="the file is corrupt or truncated",
        ) from None
    return img


def image_size(path: str | os.PathLike[str]) -> tuple[int, int] | None:
    """An image file's ``(H, W)`` from its header (nothing decoded); ``None`` if unreadable."""
    from PIL import Image

    try:
        with Image.open(path) as img:
            width, height = img.size
    except Exception:  # PIL raises OSError, SyntaxError, ValueError, ...: load_image says why
        return None
    return int(height), int(width)


def load_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an image as float32 ``[H, W, 3]`` in [0, 1] (mode handling: see the module doc).

    Args:
        path: the image file.

    Returns:
        The RGB image.

    Raises:
        DataError: the file is missing, empty, corrupt, truncated or not an image.
    """
    path = Path(path)
    img = _open(path, "image")
    mode = img.mode
    arr: np.ndarray
    if mode in _GRAY16_MODES or mode == "I":
        gray = np.asarray(img).astype(np.float32) / 65535.0
        arr = np.repeat(np.clip(gray, 0.0, 1.0)[..., None], 3, axis=2)
    elif mode == "F":
        gray = np.nan_to_num(np.asarray(img, dtype=np.float32), nan=0.0)
        arr = np.repeat(np.clip(gray, 0.0, 1.0)[..., None], 3, axis=2)
    else:
        if mode == "P" and "transparency" in img.info:
            img = img.convert("RGBA")
        if img.mode != "RGB":
            img = img.convert("RGB")
        arr = np.asarray(img, dtype=np.float32) / 255.0
    return np.ascontiguousarray(arr, dtype=np.float32)


def load_mask(path: str | os.PathLike[str], *, colour_to_gray: bool = False) -> np.ndarray:
    """Read a mask as an int64 ``[H, W]`` array of raw values (see the module doc).

    Args:
        path: the mask file.
        colour_to_gray: convert colour masks whose channels differ to luminance (PIL's
            ``L``) instead of rejecting them; for binary masks that will be thresholded.

    Returns:
        The raw mask values (before any class mapping).

    Raises:
        DataError: the file is unreadable, or a colour mask whose channels differ, or a mode
            that holds no integer labels.
    """
    path = Path(path)
    shown = display_path(path)
    img = _open(path, "mask")
    mode = img.mode
    if mode in ("L", "P") or mode in _GRAY16_MODES or mode == "I":
        arr = np.asarray(img).astype(np.int64)
    elif mode == "1":
        arr = np.asarray(img).astype(np.int64) * 255
    elif mode in ("LA", "PA", "La"):
        arr = np.asarray(img.getchannel(0)).astype(np.int64)
    elif mode in ("RGB", "RGBA", "RGBX"):
        rgb = np.asarray(img)[..., :3]
        if colour_to_gray:
            return np.asarray(img.convert("RGB").convert("L")).astype(np.int64)
        if not (
            np.array_equal(rgb[..., 0], rgb[..., 1]) and np.array_equal(rgb[..., 0], rgb[..., 2])
        ):
            raise DataError(
                f"Mask file '{shown}' is a colour ({mode}) image whose channels differ",
                hint="masks must hold class values (mode L, P or 16-bit), not colours; "
                "convert colour-coded masks to indices first",
            )
        arr = rgb[..., 0].astype(np.int64)
    elif mode == "F":
        values = np.asarray(img, dtype=np.float64)
        if not np.all(np.isfinite(values)) or not np.array_equal(values, np.round(values)):
            raise DataError(f"Mask file '{shown}' holds non-integer float values")
        arr = values.astype(np.int64)
    else:
        raise DataError(
            f"Mask file '{shown}' has PIL mode {mode}, which holds no class values",
            hint="save masks as 8-bit (L/P) or 16-bit grayscale PNG",
        )
    if arr.size and int(arr.min()) < 0:
        raise DataError(f"Mask file '{shown}' holds negative values (min {int(arr.min())})")
    return np.ascontiguousarray(arr)


def check_same_size(
    image: np.ndarray, mask: np.ndarray, image_path: os.PathLike[str], mask_path: os.PathLike[str]
) -> None:
    """Check that an image ``[H, W, 3]`` and its mask ``[H, W]`` have the same size.

    Raises:
        DataError: the sizes differ; the message names both files and both sizes.
    """
    if image.shape[:2] != mask.shape[:2]:
        ih, iw = image.shape[:2]
        mh, mw = mask.shape[:2]
        raise DataError(
            f"Mask '{display_path(mask_path)}' is {mw}x{mh} (WxH) but its image "
            f"'{display_path(image_path)}' is {iw}x{ih}",
            hint="masks must have exactly the size of their images",
        )


def _entries(directory: Path) -> list[os.DirEntry[str]]:
    try:
        return sorted(os.scandir(directory), key=lambda e: os.fsencode(e.name))
    except OSError as exc:
        raise DataError(
            f"Cannot list directory '{display_path(directory)}': {exc.strerror or exc}"
        ) from None


def _is_subdir(entry: os.DirEntry[str]) -> bool:
    try:
        return entry.is_dir(follow_symlinks=False)
    except OSError:
        return False


def _walk(root: Path, exts: tuple[str, ...], recursive: bool, problems: list[str]) -> list[Path]:
    """Files under ``root`` with a suffix in ``exts``; inaccessible ones go to ``problems``."""
    found: list[Path] = []
    stack = [root]
    while stack:
        for entry in _entries(stack.pop()):
            if entry.name.startswith("."):
                continue
            if recursive and _is_subdir(entry):
                stack.append(Path(entry.path))
                continue
            if os.path.splitext(entry.name)[1].lower() not in exts:
                continue
            try:
                if entry.is_file():
                    found.append(Path(entry.path))
            except OSError as exc:  # symlink loops (ELOOP), permission problems ...
                problems.append(
                    f"Cannot access '{display_path(entry.path)}': {exc.strerror or exc}"
                )
    return found


def list_files(
    directory: str | os.PathLike[str],
    extensions: Sequence[str],
    *,
    recursive: bool = False,
    strict: bool = True,
) -> dict[str, Path]:
    """The files of ``directory`` with one of ``extensions``, by stem, sorted.

    Hidden files (names starting with ``.``) are skipped. With ``recursive`` the tree is
    walked without following symbolic links to directories (so link loops cannot hang it)
    and keys are relative stems such as ``"city/0001"``; otherwise only direct children are
    listed. Names that are not valid UTF-8 are kept (``surrogateescape``). Every problem
    found is reported at once, in one error.

    Args:
        directory: where to look.
        extensions: lower-case suffixes with the dot, e.g. ``(".png", ".jpg")``; matched
            case-insensitively.
        recursive: descend into sub-directories.
        strict: a matching entry that cannot be accessed (broken link, link loop) is an
            error; otherwise it is skipped with a logged warning.

    Returns:
        ``{stem: path}`` in sorted stem order.

    Raises:
        DataError: the directory is missing, files share a stem (``a.jpg``, ``a.png``), or
            (``strict``) entries cannot be accessed; the message lists all of them.
    """
    root = check_dir(directory, "directory")
    inaccessible: list[str] = []
    paths = _walk(root, tuple(e.lower() for e in extensions), recursive, inaccessible)
    found: dict[str, Path] = {}
    clashes: list[str] = []
    for path in paths:
        stem = path.relative_to(root).with_suffix("").as_posix()
        if stem in found:
            clashes.append(
                f"Files '{display_path(found[stem])}' and '{display_path(path)}' share the "
                f"stem '{display_path(stem)}'"
            )
        found[stem] = path
    if inaccessible and not strict:
        logger.warning("%s; skipped", "; ".join(inaccessible))
    problems = clashes + (inaccessible if strict else [])
    if problems:
        hint = (
            "images and masks are paired by file stem, so stems must be unique"
            if clashes
            else "remove the broken link or pass strict=False"
        )
        raise DataError(problem_list(problems), hint=hint)
    return dict(sorted(found.items(), key=lambda kv: os.fsencode(kv[0])))


def problem_list(problems: Sequence[str], *, limit: int = MAX_PROBLEMS, header: str = "") -> str:
    """One message for several problems: the first ``limit``, then ``... and N more``.

    A single problem (and no ``header``) is returned as it is.

    Args:
        problems: one message per problem, each naming its file.
        limit: how many to list.
        header: the first line, e.g. ``"3 bad files in split 'train'"``; default: the count.

    Returns:
        The message.
    """
    if len(problems) == 1 and not header:
        return problems[0]
    lines = [header or f"{len(problems)} problems:"]
    lines += [f"  - {p}" for p in problems[:limit]]
    if len(problems) > limit:
        lines.append(f"  ... and {len(problems) - limit} more")
    return "\n".join(lines)


def unpaired_message(names: Iterable[str], what: str, where: str | os.PathLike[str]) -> str:
    """``"3 images in '<where>' have no mask: a, b, c"`` with at most a few names."""
    listed = sorted(names, key=os.fsencode)
    shown = ", ".join(display_path(n) for n in listed[:_MAX_LISTED])
    more = f" (and {len(listed) - _MAX_LISTED} more)" if len(listed) > _MAX_LISTED else ""
    return f"{len(listed)} {what} in '{display_path(where)}': {shown}{more}"


def pair_files(
    images: Mapping[str, Path],
    masks: Mapping[str, Path],
    *,
    images_dir: str | os.PathLike[str],
    masks_dir: str | os.PathLike[str],
    strict: bool = True,
    mask_suffix: str = "",
) -> list[tuple[str, Path, Path]]:
    """Pair images with masks by stem (a mask's stem is the image's stem + ``mask_suffix``).

    Args:
        images: ``{stem: path}`` of the images (from :func:`list_files`).
        masks: ``{stem: path}`` of the masks.
        images_dir: where the images are (for messages).
        masks_dir: where the masks are (for messages).
        strict: unpaired files are an error; otherwise skipped with a logged warning.
        mask_suffix: e.g. ``"_mask"`` when ``0001.jpg`` pairs with ``0001_mask.png``.

    Returns:
        ``[(stem, image path, mask path)]`` in sorted stem order.

    Raises:
        DataError: (``strict``) an image without a mask or a mask without an image; the
            message lists a few of their names.
    """
    pairs = [(s, images[s], masks[s + mask_suffix]) for s in images if s + mask_suffix in masks]
    paired_masks = {s + mask_suffix for s, _, _ in pairs}
    no_mask = [s for s in images if s + mask_suffix not in masks]
    no_image = [s for s in masks if s not in paired_masks]
    problems = []
    if no_mask:
        problems.append(unpaired_message(no_mask, "images have no mask", images_dir))
    if no_image:
        problems.append(unpaired_message(no_image, "masks have no image", masks_dir))
    if problems:
        message = "; ".join(problems)
        if strict:
            raise DataError(
                message, hint="images and masks pair by file stem; pass strict=False to skip"
            )
        logger.warning("%s; skipped", message)
    return pairs


def files_digest(names: Iterable[str]) -> str:
    """A short SHA-1 of the (sorted) relative file names, for config hashes."""
    digest = hashlib.sha1(usedforsecurity=False)
    for name in sorted(names, key=os.fsencode):
        digest.update(os.fsencode(name) + b"\0")
    return digest.hexdigest()[:16]
