"""How far an ONNX file's logits are from a reference: run it on onnxruntime and compare.

The reference is the torch model (an export's check) or the float file (an INT8 file's
report). Inputs are NumPy arrays in the file's input convention.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from robustseg.errors import CheckpointError
from robustseg.models.onnx.parity import logit_difference
from robustseg.models.onnx.runtime import open_session

__all__ = ["Parity", "compare", "run_file"]


@dataclass(frozen=True)
class Parity:
    """The difference between a file's logits and the reference's on the probe batches.

    Attributes:
        max_abs_diff: the largest absolute difference of any logit.
        argmax_agreement: the share of pixels whose argmax class is the same (1.0: all).
        probes: the input shapes compared (in the file's convention).
        tolerance: the largest ``max_abs_diff`` accepted (``None``: nothing is refused).
    """

    max_abs_diff: float
    argmax_agreement: float
    probes: tuple[tuple[int, ...], ...]
    tolerance: float | None = None

    @property
    def passed(self) -> bool:
        """Whether the difference is within the tolerance (always true without one)."""
        return self.tolerance is None or self.max_abs_diff <= self.tolerance

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict."""
        return {**asdict(self), "probes": [list(p) for p in self.probes]}

    def describe(self) -> str:
        """One line: the numbers and the tolerance."""
        bound = "" if self.tolerance is None else f" (tolerance {self.tolerance:g})"
        return (
            f"max |logit diff| {self.max_abs_diff:.3g}{bound}, argmax agreement "
            f"{self.argmax_agreement:.6f} over {len(self.probes)} probe batch(es)"
        )


def run_file(
    path: str | os.PathLike[str], batches: Sequence[np.ndarray], *, label: str | None = None
) -> list[np.ndarray]:
    """The file's first output (the logits) for each input batch.

    Args:
        path: the ONNX file.
        batches: its inputs.
        label: how errors name the file (default: its path).

    Raises:
        CheckpointError: the file cannot be loaded or run on a batch (its shape named).
    """
    runner = open_session(path, label=label)
    name = runner.get_inputs()[0].name
    outputs = []
    for batch in batches:
        try:
            outputs.append(np.asarray(runner.run(None, {name: batch})[0]))
        except Exception as exc:  # onnxruntime raises its own exception types
            raise CheckpointError(
                f"onnxruntime cannot run '{label or path}' on an input of shape "
                f"{list(batch.shape)}: {exc}",
                hint="an export with dynamic axes must run at other sizes; try --static-shape "
                "or the other exporter",
            ) from None
    return outputs


def compare(
    got: Sequence[np.ndarray],
    reference: Sequence[np.ndarray],
    probes: Sequence[tuple[int, ...]],
    *,
    tolerance: float | None,
) -> Parity:
    """The :class:`Parity` of logits ``got`` against ``reference``, batch by batch.

    Raises:
        CheckpointError: a batch's logits have another shape than the reference's.
    """
    worst, same, total = 0.0, 0, 0
    for mine, theirs in zip(got, reference, strict=True):
        if mine.shape != theirs.shape:
            raise CheckpointError(
                f"Expected logits of shape {list(theirs.shape)} from the ONNX file, but got "
                f"{list(mine.shape)}"
            )
        diff, agreeing, pixels = logit_difference(mine, theirs)
        worst, same, total = max(worst, diff), same + agreeing, total + pixels
    agreement = same / total if total else 1.0
    return Parity(worst, agreement, tuple(tuple(p) for p in probes), tolerance)
