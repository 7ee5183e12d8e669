"""What the ``onnx`` model entry costs against the native torch entry of the same weights.

For each architecture (SegFormer-B0; DeepLabV3, Unet and PSPNet with an smp ResNet-18
encoder, random weights) at 128x128 (SegFormer-B0 also at 256x256) the native model is
exported with :func:`robustseg.export.export_onnx` (legacy exporter, opset 17, dynamic
batch and size; PSPNet with the dynamo exporter, opset 18, at a static shape: the legacy
exporter cannot export it) and loaded back through the ``onnx`` entry. Then the same passes through
:func:`robustseg.engine.evaluate` on ``--images`` synthetic-indoor test images in one batch:

- ``clean``: a clean evaluation;
- ``pgd10``: PGD-10 (L-inf, eps 4/255) on them.

Each pass runs once to warm up, then ``--repeats`` rounds interleaved (native, onnx, native,
onnx, ...) so that machine noise hits both; the best of the rounds is printed with the ratio
onnx / native (target <= 1.2x). Then:

- SegFormer-B0 exported at 512x512: the seconds of ``MODELS.create("onnx", ...)`` on a
  static file (parity probe 512x512) and a dynamic one (probe 64x64): read, conversion,
  onnxruntime session, parity check (target < 10 s);
- ``score_with="onnxruntime"`` (SegFormer-B0 at 128): the seconds per image a clean
  evaluation adds over the same evaluation without it (and the part spent inside the runtime
  scorer), against plain onnxruntime forwards on the same file: one run per image (batch 1,
  as the scorer and a robot run the file) and the per-image share of one batched run
  (target: the added cost is at most one forward per image); at least 8 images, best of at
  least 7 rounds.

One torch thread and one onnxruntime intra-op thread (the entry's session takes torch's
thread count) unless ``--threads`` says otherwise.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/onnx_entry_cost.py
    .venv/bin/python benchmarks/onnx_entry_cost.py --only segformer-b0 --images 2 --repeats 1
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch

from robustseg import ATTACKS, DATASETS, MODELS
from robustseg.engine import evaluate
from robustseg.export import export_onnx
from robustseg.models.build import build_model

#: name -> (MODELS name, arguments, exporter, dynamic axes, sizes).
CASES: dict[str, tuple[str, dict[str, Any], str, bool, tuple[int, ...]]] = {
    "segformer-b0": ("segformer", {"variant": "b0"}, "legacy", True, (128, 256)),
    "deeplabv3-r18": ("deeplabv3", {"encoder_name": "resnet18"}, "legacy", True, (128,)),
    "unet-r18": ("smp", {"arch": "Unet", "encoder_name": "resnet18"}, "legacy", True, (128,)),
    "pspnet-r18": ("pspnet", {"encoder_name": "resnet18"}, "dynamo", False, (128,)),
}


def _data(size: int, images: int) -> Any:
    return DATASETS.create("synthetic-indoor", split="test", num_items=images, image_size=size)


def _native(case: str, num_classes: int) -> torch.nn.Module:
    name, kwargs, *_ = CASES[case]
    extra = {} if name == "segformer" else {"encoder_weights": None}
    return build_model(name, num_classes=num_classes, seed=0, **kwargs, **extra).eval()


def _export(model: torch.nn.Module, case: str, size: int, folder: Path) -> Path:
    _, _, exporter, dynamic, _ = CASES[case]
    out = folder / f"{case}_{size}.onnx"
    # the dynamo exporter writes opset 18 and cannot convert this graph down to 17
    opset = 18 if exporter == "dynamo" else 17
    export_onnx(
        model, out, opset=opset, dynamic=dynamic, image_size=(size, size), exporter=exporter
    )
    return out


def _passes(data: Any) -> dict[str, Callable[[torch.nn.Module], Any]]:
    def clean(model: torch.nn.Module) -> Any:
        return evaluate(model, data, batch_size=len(data), device="cpu")

    def pgd10(model: torch.nn.Module) -> Any:
        attack = ATTACKS.create("pgd", eps=4 / 255, steps=10, seed=0)
        return evaluate(model, data, attack=attack, batch_size=len(data), device="cpu")

    return {"clean": clean, "pgd10": pgd10}


def _seconds(run: Callable[[], Any]) -> float:
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


def interleaved(runs: dict[str, Callable[[], Any]], repeats: int) -> dict[str, float]:
    """Best seconds of each run: one warm-up each, then ``repeats`` interleaved rounds."""
    for run in runs.values():
        run()
    best = {name: float("inf") for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            best[name] = min(best[name], _seconds(run))
    return best


def compare_entries(case: str, size: int, args: argparse.Namespace, folder: Path) -> None:
    """Print clean and PGD-10 seconds, native vs onnx, for one architecture and size."""
    data = _data(size, args.images)
    native = _native(case, data.num_classes)
    path = _export(native, case, size, folder)
    onnx_model = MODELS.create("onnx", path=str(path), num_classes=data.num_classes)
    for pass_name, run in _passes(data).items():
        best = interleaved(
            {"native": partial(run, native), "onnx": partial(run, onnx_model)}, args.repeats
        )
        ratio = best["onnx"] / best["native"]
        print(
            f"{case:<15}{size:>5}  {pass_name:<7}{best['native']:>9.3f}{best['onnx']:>9.3f}"
            f"{ratio:>8.3f}",
            flush=True,
        )


def build_seconds(folder: Path) -> None:
    """Print the seconds the onnx entry takes to build SegFormer-B0 exported at 512x512:
    a static file (its parity probe is 512x512) and a dynamic one (a 64x64 probe)."""
    native = _native("segformer-b0", 2)
    for dynamic in (False, True):
        path = folder / f"b0_512_{'dynamic' if dynamic else 'static'}.onnx"
        export_onnx(native, path, opset=17, dynamic=dynamic, image_size=(512, 512))
        times = []
        for _ in range(2):  # the second build sees warm caches, as a bench's later cells do
            start = time.perf_counter()
            model = MODELS.create("onnx", path=str(path), num_classes=2)
            times.append(time.perf_counter() - start)
        parity = model.describe()["parity"]
        print(
            f"segformer-b0 512x512 {'dynamic' if dynamic else 'static'} file, onnx entry build "
            f"(read + convert + session + parity on {parity['probe_shape']}): {times[0]:.2f} s "
            f"first, {times[1]:.2f} s second; max abs logit diff "
            f"{parity['max_abs_logit_diff']:.1e} (target < 10 s)",
            flush=True,
        )


class _TimedScorer:
    """A runtime scorer that adds up the seconds its calls take."""

    def __init__(self, scorer: Any) -> None:
        self.scorer, self.name, self.seconds = scorer, scorer.name, 0.0

    def __call__(self, x01: torch.Tensor) -> torch.Tensor:
        start = time.perf_counter()
        logits: torch.Tensor = self.scorer(x01)
        self.seconds += time.perf_counter() - start
        return logits


def runtime_scoring_cost(args: argparse.Namespace, folder: Path) -> None:
    """Print the seconds per image ``score_with="onnxruntime"`` adds to a clean evaluation
    (the difference of the evaluations, and the time inside the runtime scorer), against one
    plain onnxruntime forward per image."""
    # The added cost is a difference of two evaluations: 8 images and 7 rounds at least,
    # or the machine's noise is as large as the difference.
    data = _data(128, max(args.images, 8))
    path = _export(_native("segformer-b0", data.num_classes), "segformer-b0", 128, folder)
    plain = MODELS.create("onnx", path=str(path), num_classes=data.num_classes)
    scored = MODELS.create(
        "onnx", path=str(path), num_classes=data.num_classes, score_with="onnxruntime"
    )
    timed = _TimedScorer(scored.runtime_scorer)
    scored.__dict__["_runtime_scorer"] = timed  # where OnnxModel keeps it
    session = timed.scorer.runtime.session
    array = torch.stack([data[i][0] for i in range(len(data))]).numpy()
    clean = _passes(data)["clean"]

    def scored_run() -> Any:
        timed.seconds = 0.0
        result = clean(scored)
        inside.append(timed.seconds)
        return result

    inside: list[float] = []
    runs = {"plain": partial(clean, plain), "scored": scored_run}
    runs["ort"] = lambda: [session.run(None, {"images": image[None]}) for image in array]
    runs["ort_batched"] = lambda: session.run(None, {"images": array})
    best = interleaved(runs, max(args.repeats, 7))
    n = len(data)
    added, scorer = (best["scored"] - best["plain"]) / n, min(inside) / n
    ort, batched = best["ort"] / n, best["ort_batched"] / n
    print(
        f"score_with=onnxruntime, segformer-b0 128x128, {n} images: clean eval "
        f"{best['plain'] / n:.4f} s/image plain, {best['scored'] / n:.4f} scored: added "
        f"{added:.4f} s/image ({scorer:.4f} inside the scorer) vs one onnxruntime forward "
        f"per image {ort:.4f} s: {added / ort:.2f} forwards ({scorer / ort:.2f} inside); vs "
        f"the per-image share of one batched forward {batched:.4f} s: {added / batched:.2f} "
        f"({scorer / batched:.2f} inside)",
        flush=True,
    )


def main() -> None:
    """Print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=4, help="images per pass (one batch)")
    parser.add_argument("--repeats", type=int, default=3, help="timed rounds after a warm-up")
    parser.add_argument("--threads", type=int, default=1, help="torch / onnxruntime threads")
    parser.add_argument("--only", nargs="*", choices=sorted(CASES), help="these models only")
    parser.add_argument("--skip-entries", action="store_true", help="no native/onnx table")
    parser.add_argument("--skip-build", action="store_true", help="no 512x512 build timing")
    parser.add_argument("--skip-scoring", action="store_true", help="no score_with timing")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_entries:
            print(f"{'model':<15}{'size':>5}  {'pass':<7}{'native':>9}{'onnx':>9}{'ratio':>8}")
            for case in args.only or CASES:
                for size in CASES[case][4]:
                    compare_entries(case, size, args, Path(tmp))
        if not args.skip_build:
            build_seconds(Path(tmp))
        if not args.skip_scoring:
            runtime_scoring_cost(args, Path(tmp))


if __name__ == "__main__":
    main()
