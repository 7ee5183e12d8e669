"""Comparing per-image results computed in different batches.

A model's forward pass is not bit-identical across batch sizes: matrix kernels block and
round differently at different sizes, and how differs between processors. An attack's sign
steps can turn such a 1e-7 difference into another step at a pixel. Results that are per
image by design (sample ids, not batch positions, seed everything) are therefore compared up
to that rounding: the predicted class of a small share of pixels may differ, nothing else.
Comparisons of one computation repeated in the same batch stay bit-exact.
"""

from __future__ import annotations

import torch

#: The share of pixels whose predicted class may differ between two batch compositions.
MAX_CHANGED_SHARE = 0.002


def assert_confusions_match(got: torch.Tensor, expected: torch.Tensor) -> None:
    """Per-image confusion matrices ``[N, C, C]`` of the same images, batched differently.

    Each image must count the same pixels per true class (rows), and at most
    :data:`MAX_CHANGED_SHARE` of all pixels may have moved to another predicted class.
    """
    assert got.shape == expected.shape, (got.shape, expected.shape)
    assert torch.equal(got.sum(-1), expected.sum(-1)), "the true-class counts differ"
    moved = float((got.long() - expected.long()).abs().sum()) / 2  # a pixel moves one count
    share = moved / max(float(expected.sum()), 1.0)
    assert share <= MAX_CHANGED_SHARE, f"{share:.4%} of the pixels changed class"


def assert_predictions_match(got: torch.Tensor, expected: torch.Tensor) -> None:
    """Predicted label maps ``[N, H, W]`` of the same images, batched differently: at most
    :data:`MAX_CHANGED_SHARE` of the pixels differ."""
    assert got.shape == expected.shape, (got.shape, expected.shape)
    share = float((got != expected).float().mean())
    assert share <= MAX_CHANGED_SHARE, f"{share:.4%} of the pixels changed class"
