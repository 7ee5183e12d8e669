"""ONNX -> torch conversion across architectures, opsets and exporters, against onnxruntime.

For each architecture (tiny configurations, 32 px exports) x opset x exporter, prints whether
``robustseg.models.onnx.to_torch.to_torch`` converts the graph, the largest absolute logit
difference to onnxruntime on the same input (batch 3 at 64x48 px where the graph's axes
are dynamic), and the conversion seconds. Then the full-size SegFormer-B0 at 512x512 (legacy
exporter, opset 17): conversion plus the parity check, which the issue wants under 10 s.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/onnx_conversion.py
    .venv/bin/python benchmarks/onnx_conversion.py --skip-dynamo   # the legacy exporter only
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import tempfile
import time
from pathlib import Path
from types import ModuleType

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import onnx
import torch

from robustseg.errors import CheckpointError
from robustseg.models.onnx.to_torch import to_torch

ROOT = Path(__file__).resolve().parents[1]
EXPORTS = [(16, False), (17, False), (18, False), (18, True)]


def _exports() -> ModuleType:
    path = ROOT / "tests" / "models" / "onnx_exports.py"
    spec = importlib.util.spec_from_file_location("onnx_exports", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _row(path: Path, x: torch.Tensor, helpers: ModuleType) -> tuple[str, str, float]:
    """(converts, max abs logit diff, seconds for conversion + parity check)."""
    start = time.perf_counter()
    try:
        module = to_torch(onnx.load(str(path)), source=str(path))
    except CheckpointError as exc:
        return f"no ({exc.message[:60]})", "-", time.perf_counter() - start
    with torch.no_grad():
        diff = (module(x) - helpers.run_onnxruntime(path, x)).abs().max().item()
    return "yes", f"{diff:.1e}", time.perf_counter() - start


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-dynamo", action="store_true", help="legacy exporter only")
    parser.add_argument("--skip-b0", action="store_true", help="no full-size SegFormer-B0")
    args = parser.parse_args()
    helpers = _exports()
    print(f"{'model':<14}{'opset':>6}  {'exporter':<9}{'converts':<10}{'max diff':>10}{'s':>7}")
    with tempfile.TemporaryDirectory() as tmp:
        for arch in helpers.ARCHES:
            for opset, dynamo in EXPORTS:
                if dynamo and args.skip_dynamo:
                    continue
                axes = helpers.dynamic_axes(arch, dynamo)
                exporter = "dynamo" if dynamo else "legacy"
                try:
                    path = helpers.export(helpers.tiny_model(arch), Path(tmp) / f"{arch}.onnx",
                                          opset=opset, dynamo=dynamo, axes_kept=axes)  # fmt: skip
                except Exception as exc:  # the exporter's own failure: nothing to convert
                    print(
                        f"{arch:<14}{opset:>6}  {exporter:<9}(export fails: {type(exc).__name__})"
                    )
                    continue
                x = helpers.sample_images(arch, dynamo)
                converts, diff, seconds = _row(path, x, helpers)
                print(f"{arch:<14}{opset:>6}  {exporter:<9}{converts:<10}{diff:>10}{seconds:>7.2f}")
        if not args.skip_b0:
            model = helpers.tiny_model("segformer", variant="b0")
            path = helpers.export(model, Path(tmp) / "b0.onnx", opset=17, dynamo=False)
            converts, diff, seconds = _row(path, torch.rand(1, 3, 512, 512), helpers)
            name = "segformer-b0"
            print(f"{name:<14}{17:>6}  {'legacy':<9}{converts:<10}{diff:>10}{seconds:>7.2f}"
                  "  (512x512, conversion + parity check)")  # fmt: skip


if __name__ == "__main__":
    main()
