"""Drawing shared by the attack command and the report (robustseg.visualize)."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
import torch

from robustseg import visualize
from robustseg.visualize import (
    PALETTE,
    amplified_perturbation,
    class_palette,
    image_to_uint8,
    mask_to_rgb,
    panel,
)


def test_palette_and_masks() -> None:
    assert PALETTE[0] == (200, 40, 40) and PALETTE[1] == (40, 180, 70)
    assert len(set(PALETTE)) == len(PALETTE) == 12
    assert class_palette(2, free_class=0) == [PALETTE[1], PALETTE[0]]
    rgb = mask_to_rgb(torch.tensor([[0, 1], [255, 7]]), 2, ignore_colour=(0, 0, 0))
    assert rgb.dtype == np.uint8 and rgb.shape == (2, 2, 3)
    assert rgb[1, 0].tolist() == [0, 0, 0] and rgb[1, 1].tolist() == [0, 0, 0]


def test_amplified_perturbation_spans_the_range() -> None:
    clean = torch.full((3, 4, 4), 0.5)
    adversarial = clean.clone()
    adversarial[0, 0, 0] += 0.01
    adversarial[1, 1, 1] -= 0.01
    rgb, factor = amplified_perturbation(clean, adversarial)
    assert factor == pytest.approx(50.0)
    assert rgb[0, 0, 0] == 255 and rgb[1, 1, 1] == 0 and rgb[2, 2, 2] == 128
    grey, one = amplified_perturbation(clean, clean)
    assert one == 1.0 and (grey == 128).all()


def test_panel_puts_tiles_side_by_side() -> None:
    tile = image_to_uint8(torch.rand(3, 20, 30))
    drawn = panel([tile, tile, tile], ["a", "b", "c"], "caption")
    # 20 px tiles are enlarged 8x to reach 160 px; 4 px between tiles; caption and titles.
    assert drawn.dtype == np.uint8 and drawn.shape == (20 + 16 + 160, 3 * 240 + 2 * 4, 3)
    assert np.array_equal(drawn[36:, :240][::8, ::8], tile)
    with pytest.raises(ValueError, match="one title each"):
        panel([tile, tile], ["a"], "caption")
    with pytest.raises(ValueError, match="one size"):
        panel([tile, tile[:10]], ["a", "b"], "caption")


def test_module_example() -> None:
    result = doctest.testmod(visualize)
    assert result.attempted > 0 and result.failed == 0
