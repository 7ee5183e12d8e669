"""Tiny robustseg models exported to ONNX the way deployments do (shared by the ONNX tests).

Also loaded by ``benchmarks/onnx_conversion.py``.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from pathlib import Path
from typing import Any

import torch

from robustseg.models.build import build_model
from robustseg.models.smp_models import DeepLabV3, PSPNet, SMPModel

#: architecture -> build_model arguments of its tiny configuration.
ARCHES: dict[str, dict[str, Any]] = {
    "segformer": {"name": "segformer", "variant": "tiny"},
    "deeplabv3": {"name": "deeplabv3", **DeepLabV3.tiny_kwargs},
    "pspnet": {"name": "pspnet", **PSPNet.tiny_kwargs},
    "unet": {"name": "smp", **SMPModel.tiny_kwargs},
}
#: The dynamic axes a graph can have, by (architecture, dynamo exporter); others: batch, H, W.
#: PSPNet's adaptive pooling: the legacy exporter cannot export robustseg's PSPNet at all
#: (adaptive_avg_pool2d of a padded input), the dynamo exporter's graph is only right at the
#: export H, W. The dynamo exporter specialises
#: transformers' SegFormer to its H, W.
DYNAMIC_AXES: dict[tuple[str, bool], tuple[int, ...]] = {
    ("pspnet", False): (),
    ("pspnet", True): (0,),
    ("segformer", True): (0,),
}


def dynamic_axes(arch: str, dynamo: bool) -> tuple[int, ...]:
    """The axes of ``images`` that stay dynamic in this architecture's export."""
    return DYNAMIC_AXES.get((arch, dynamo), (0, 2, 3))


def sample_images(arch: str, dynamo: bool, seed: int = 1) -> torch.Tensor:
    """Images with another batch size and H, W than the export's, where the graph allows."""
    axes = dynamic_axes(arch, dynamo)
    shape = (3 if 0 in axes else 1, 3, *((64, 48) if 2 in axes else (32, 32)))
    return torch.rand(shape, generator=torch.Generator().manual_seed(seed))


def tiny_model(arch: str, **overrides: Any) -> torch.nn.Module:
    """The architecture's tiny model (seed 0, 2 classes), in eval mode, ready to export."""
    kwargs = {**ARCHES[arch], **overrides}
    model = build_model(kwargs.pop("name"), num_classes=2, seed=0, **kwargs).eval()
    model.check_inputs = False  # a data-dependent check torch.export cannot trace
    return model


def export(
    model: torch.nn.Module,
    path: Path,
    *,
    opset: int,
    dynamo: bool,
    axes_kept: tuple[int, ...] = (0, 2, 3),
) -> Path:
    """Write ``model`` to ``path`` with input ``images`` and output ``logits`` (32 px).

    ``axes_kept`` are the dynamic axes (batch, H, W by default).
    """
    names = {0: "batch", 2: "height", 3: "width"}
    axes = {axis: names[axis] for axis in axes_kept}
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        if dynamo:
            auto = torch.export.Dim.AUTO
            shapes = {"x": {axis: auto for axis in axes} or None}
            program = torch.onnx.export(
                model, (torch.rand(2, 3, 32, 32),), None, dynamo=True, opset_version=opset,
                input_names=["images"], output_names=["logits"], dynamic_shapes=shapes,
                verbose=False,
            )  # fmt: skip
            assert program is not None
            program.save(str(path))
        else:
            torch.onnx.export(
                model, (torch.rand(1, 3, 32, 32),), str(path), dynamo=False,
                opset_version=opset, input_names=["images"], output_names=["logits"],
                dynamic_axes={"images": axes, "logits": axes},
            )  # fmt: skip
    return path


def run_onnxruntime(path: Path, x: torch.Tensor) -> torch.Tensor:
    """The graph's logits for ``x`` on onnxruntime's CPU provider."""
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (logits,) = session.run(None, {session.get_inputs()[0].name: x.detach().numpy()})
    return torch.from_numpy(logits)
