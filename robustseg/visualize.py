"""Drawing shared by ``robustseg attack`` and the bench's report, as uint8 RGB arrays.

Masks get one colour per class: on free-space data the free class is green and obstacles
red; other classes get distinct colours (never green, so free space stays unambiguous);
ignored pixels get ``ignore_colour``. Perturbations are amplified to the full range:
``0.5 + delta / (2 max|delta|)`` (grey = unchanged). :func:`panel` puts tiles side by side
under a caption (the attack command's per-image panels). :func:`certificate_overlay` draws
a certified prediction over its image: certified free space green, certified obstacles red
(other classes in their colours without a free-space class), abstained pixels in
:data:`ABSTAIN_COLOUR`.

Example:
    >>> import torch
    >>> from robustseg.visualize import mask_to_rgb
    >>> mask = torch.tensor([[0, 1], [255, 1]])
    >>> mask_to_rgb(mask, num_classes=2, free_class=1)[0].tolist()
    [[200, 40, 40], [40, 180, 70]]
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "ABSTAIN_COLOUR",
    "FREE_COLOUR",
    "IGNORE_GREY",
    "PALETTE",
    "amplified_perturbation",
    "certificate_overlay",
    "class_palette",
    "image_to_uint8",
    "mask_to_rgb",
    "panel",
]

# The palette below as hex RGB codes.
_HEX = "c82828 28b446 325ad2 e6c828 aa3cbe 28bec8 f08228 8c8c8c 78461e fa96c8 64a028 143c64"
#: Class colours in order (the first two: obstacle red, free green).
PALETTE: tuple[tuple[int, int, int], ...] = tuple(
    (int(code[0:2], 16), int(code[2:4], 16), int(code[4:6], 16)) for code in _HEX.split(" ")
)
#: The colour of the free-space class.
FREE_COLOUR = PALETTE[1]
#: Ignored pixels in the HTML report.
IGNORE_GREY = (160, 160, 160)
#: Abstained pixels of a certified prediction (a light violet no class uses: "unknown").
ABSTAIN_COLOUR = (190, 150, 230)


def _numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):
        value = (
            value.detach().float().cpu().numpy()
            if value.is_floating_point()
            else (value.detach().cpu().numpy())
        )
    return np.asarray(value)


def class_palette(num_classes: int, free_class: int | None = None) -> list[tuple[int, int, int]]:
    """One RGB colour per class.

    Args:
        num_classes: number of classes.
        free_class: the free-space class, drawn green; the other classes take the remaining
            colours in order (so a binary obstacle/free dataset is red/green).

    Returns:
        ``num_classes`` colours (beyond the palette, further distinct colours are derived).
    """
    if free_class is None:
        colours = list(PALETTE)
    else:
        others = [c for c in PALETTE if c != FREE_COLOUR and c != PALETTE[10]]
        colours = [*others[:free_class], FREE_COLOUR, *others[free_class:]]
    while len(colours) < num_classes:
        i = len(colours)
        colours.append(((i * 97) % 256, (i * 57 + 80) % 256, (i * 151 + 30) % 256))
    return colours[:num_classes]


def mask_to_rgb(
    mask: Any,
    num_classes: int,
    ignore_index: int = 255,
    *,
    free_class: int | None = None,
    ignore_colour: tuple[int, int, int] = IGNORE_GREY,
) -> np.ndarray:
    """A label mask ``[H, W]`` (tensor or array) as ``[H, W, 3]`` uint8 RGB.

    Args:
        mask: class indices; ``ignore_index`` and out-of-range values get ``ignore_colour``.
        num_classes: number of classes.
        ignore_index: the label of unlabelled pixels.
        free_class: the free-space class (green), see :func:`class_palette`.
        ignore_colour: colour of ignored pixels.

    Returns:
        The RGB image.
    """
    colours = np.array(
        [*class_palette(num_classes, free_class), ignore_colour], dtype=np.uint8
    ).reshape(-1, 3)
    values = _numpy(mask).astype(np.int64)
    index = np.where((values >= 0) & (values < num_classes), values, num_classes)
    index = np.where(values == ignore_index, num_classes, index)
    return colours[index]


def image_to_uint8(image: Any) -> np.ndarray:
    """An image ``[3, H, W]`` with values in [0, 1] as ``[H, W, 3]`` uint8 (rounded)."""
    array = np.clip(_numpy(image).astype(np.float32), 0.0, 1.0).transpose(1, 2, 0)
    return (array * 255.0 + 0.5).astype(np.uint8)


def amplified_perturbation(clean: Any, adversarial: Any) -> tuple[np.ndarray, float]:
    """The perturbation ``adversarial - clean`` stretched to be visible.

    Args:
        clean, adversarial: images ``[3, H, W]`` in [0, 1].

    Returns:
        ``(rgb, factor)``: ``[H, W, 3]`` uint8 of ``0.5 + delta * factor`` with
        ``factor = 1 / (2 max|delta|)`` (grey where unchanged; factor 1 when nothing changed).
    """
    delta = _numpy(adversarial).astype(np.float64) - _numpy(clean).astype(np.float64)
    peak = float(np.abs(delta).max()) if delta.size else 0.0
    factor = 1.0 / (2.0 * peak) if peak > 0 else 1.0
    return image_to_uint8(0.5 + delta * factor), factor


_TITLE_HEIGHT = 16
_CAPTION_HEIGHT = 20
_GAP = 4


def panel(
    tiles: Sequence[np.ndarray], titles: Sequence[str], caption: str, *, min_height: int = 160
) -> np.ndarray:
    """Tiles of one size side by side, each under its title, all under a caption.

    Args:
        tiles: ``[H, W, 3]`` uint8 images of the same size (e.g. from :func:`image_to_uint8`
            and :func:`mask_to_rgb`).
        titles: one title per tile.
        caption: the line above everything.
        min_height: tiles are enlarged (nearest neighbour, by a whole factor) to at least
            this height, so that small images stay readable.

    Returns:
        The panel as ``[height, width, 3]`` uint8 RGB on white.

    Raises:
        ValueError: no tiles, tiles of different sizes, or not one title per tile.
    """
    from PIL import Image, ImageDraw, ImageFont

    if not tiles or len(titles) != len(tiles) or len({t.shape for t in tiles}) != 1:
        raise ValueError(
            f"Expected tiles of one size with one title each, but got {len(tiles)} tiles of "
            f"sizes {sorted({t.shape for t in tiles})} and {len(titles)} titles"
        )
    height, width = tiles[0].shape[:2]
    scale = max(1, math.ceil(min_height / height))
    tile_h, tile_w = height * scale, width * scale
    size = (len(tiles) * (tile_w + _GAP) - _GAP, _CAPTION_HEIGHT + _TITLE_HEIGHT + tile_h)
    canvas = Image.new("RGB", size, (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    font = ImageFont.load_default()
    draw.text((4, 4), caption, fill=(0, 0, 0), font=font)
    for i, (tile, title) in enumerate(zip(tiles, titles, strict=True)):
        x = i * (tile_w + _GAP)
        draw.text((x + 2, _CAPTION_HEIGHT + 2), title, fill=(0, 0, 0), font=font)
        image = Image.fromarray(tile).resize((tile_w, tile_h), Image.Resampling.NEAREST)
        canvas.paste(image, (x, _CAPTION_HEIGHT + _TITLE_HEIGHT))
    return np.asarray(canvas)


def certificate_overlay(
    image: Any,
    certified: Any,
    num_classes: int,
    *,
    free_class: int | None = None,
    abstain: int = 255,
    opacity: float = 0.6,
) -> np.ndarray:
    """A certified prediction ``[H, W]`` drawn over its image ``[3, H, W]`` (in [0, 1]).

    With a free-space class, certified free space is green and every certified obstacle
    class red; without one, each certified class takes its :func:`class_palette` colour.
    Abstained pixels (``abstain``) are :data:`ABSTAIN_COLOUR`. Colours are blended with
    the image at ``opacity``.

    Returns:
        ``[H, W, 3]`` uint8 RGB.
    """
    values = _numpy(certified).astype(np.int64)
    if free_class is None:
        colours = class_palette(num_classes)
    else:
        colours = [FREE_COLOUR if c == free_class else PALETTE[0] for c in range(num_classes)]
    table = np.array([*colours, ABSTAIN_COLOUR], dtype=np.float64).reshape(-1, 3)
    index = np.where((values >= 0) & (values < num_classes), values, num_classes)
    index = np.where(values == abstain, num_classes, index)
    base = image_to_uint8(image).astype(np.float64)
    blended = (1.0 - opacity) * base + opacity * table[index]
    return np.clip(np.round(blended), 0, 255).astype(np.uint8)
