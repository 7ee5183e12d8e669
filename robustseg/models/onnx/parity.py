"""Does the converted module compute what onnxruntime computes? :func:`check_parity`.

On a seeded, dataset-free probe (smooth random images: seeded noise on a coarse grid,
upsampled bilinearly) the converted module's logits are compared with onnxruntime's on the
file: the largest absolute logit difference and the fraction of pixels whose argmax agrees.
A float graph must match to ``parity_tolerance`` (max-abs); an INT8 file's stand-in (fake
quantisation in float) is not exact, so by default it is judged by argmax agreement
(``parity_agreement``) alone. Both can be given; each one given is checked.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from robustseg.errors import CheckpointError
from robustseg.validation import check_float

__all__ = [
    "DEFAULT_AGREEMENT",
    "DEFAULT_TOLERANCE",
    "check_parity",
    "logit_difference",
    "probe_images",
]

#: The default max-abs logit tolerance of a float graph.
DEFAULT_TOLERANCE = 1e-3
#: The default argmax agreement of an INT8 file's stand-in.
DEFAULT_AGREEMENT = 0.95
#: The probe's size for a graph whose input size is dynamic.
DYNAMIC_PROBE = (64, 64)
_PROBE_SEED = 0


def probe_images(size: Sequence[int], batch: int = 2, seed: int = _PROBE_SEED) -> torch.Tensor:
    """``batch`` smooth random RGB images in [0, 1] of ``size`` (height, width), seeded."""
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand(batch, 3, 8, 8, generator=gen)
    images = F.interpolate(coarse, size=tuple(size), mode="bilinear", align_corners=False)
    return images.clamp(0.0, 1.0)


def logit_difference(ours: np.ndarray, theirs: np.ndarray) -> tuple[float, int, int]:
    """``(max abs logit difference, pixels whose argmax agrees, pixels)`` of two logits
    arrays ``[B, C, H, W]`` of the same shape (NaN counts as an infinite difference)."""
    if ours.size == 0:
        return 0.0, 0, 0
    diff = np.abs(ours.astype(np.float64) - theirs.astype(np.float64))
    worst = float(np.nan_to_num(diff, nan=np.inf).max())
    same = int((ours.argmax(axis=1) == theirs.argmax(axis=1)).sum())
    return worst, same, ours.shape[0] * int(np.prod(ours.shape[2:]))


def _limits(
    tolerance: float | None, agreement: float | None, quantized: bool
) -> tuple[float | None, float | None]:
    if tolerance is not None:
        tolerance = check_float("parity_tolerance", tolerance, low=0.0)
    if agreement is not None:
        agreement = check_float("parity_agreement", agreement, low=0.0, high=1.0)
    if tolerance is None and agreement is None:
        return (None, DEFAULT_AGREEMENT) if quantized else (DEFAULT_TOLERANCE, None)
    return tolerance, agreement


def check_parity(
    converted: Callable[[torch.Tensor], torch.Tensor],
    runtime: Callable[[torch.Tensor], torch.Tensor],
    *,
    size: Sequence[int],
    path: str,
    quantized: bool,
    tolerance: float | None = None,
    agreement: float | None = None,
) -> dict[str, Any]:
    """Compare ``converted(x)`` with ``runtime(x)`` (both logits ``[B, C, H, W]``) on a probe.

    Args:
        converted: the converted module's logits of images in [0, 1].
        runtime: onnxruntime's logits of the same images.
        size: the probe's (height, width).
        path: the file, for the error.
        quantized: the file is INT8 (default: judged by argmax agreement).
        tolerance: the largest max-abs logit difference allowed (``parity_tolerance``).
        agreement: the smallest argmax agreement allowed (``parity_agreement``).

    Returns:
        ``{max_abs_logit_diff, argmax_agreement, probe_shape, parity_tolerance,
        parity_agreement}``.

    Raises:
        ConfigError: a bad tolerance or agreement.
        CheckpointError: the outputs differ beyond a limit (both numbers and both limits).
    """
    tolerance, agreement = _limits(tolerance, agreement, quantized)
    probe = probe_images(size)
    with torch.no_grad():
        ours = converted(probe).float()
        theirs = runtime(probe).float()
    if ours.shape != theirs.shape:
        raise CheckpointError(
            f"The converted ONNX file '{path}' outputs logits of shape {list(ours.shape)}, but "
            f"onnxruntime outputs {list(theirs.shape)}",
            hint="the converter does not support this graph; report it with the file",
        )
    diff, same, total = logit_difference(ours.cpu().numpy(), theirs.cpu().numpy())
    agree = same / total if total else 1.0
    report = {
        "max_abs_logit_diff": diff,
        "argmax_agreement": agree,
        "probe_shape": list(probe.shape),
        "parity_tolerance": tolerance,
        "parity_agreement": agreement,
    }
    too_far = tolerance is not None and not diff <= tolerance  # NaN fails too
    too_few = agreement is not None and not agree >= agreement
    if too_far or too_few:
        raise CheckpointError(
            f"The converted ONNX file '{path}' does not match onnxruntime on a probe "
            f"{list(probe.shape)}: max abs logit difference {diff:.3g} (parity_tolerance "
            f"{tolerance}), argmax agreement {agree:.4f} (parity_agreement {agreement})",
            hint="the converter does not compute this graph faithfully; raise "
            "parity_tolerance / lower parity_agreement only if you accept that",
        )
    return report
