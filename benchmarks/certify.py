"""The cost of certification against the forward passes it needs (target: <= 1.10x).

SegCertify runs ``n0 + n`` forward passes per image; everything else (drawing the noise per
sample from its own seed, counting the classes, the binomial tests and the Holm correction
over the pixels) should cost little more. For each image size this times
``robustseg.certify.certify`` on a SegFormer-B0 (random weights: the cost does not depend on
them) against ``n0 + n`` forward passes of the same model on noisy images in the same
batches, and prints the ratio, the seconds per image and, under a ``max_memory`` budget,
the micro-batch sizes and the peak memory (CUDA: measured; elsewhere: the estimate the
micro-batches are sized from). Each timing is the best of ``--repeats`` runs, taken in
alternation. On a busy machine forward passes vary from run to run more than the
overhead; the share of ``certify``'s time spent outside the model's forward passes (noise,
counting, tests, the two passes of the determinism check are forward passes) is measured
within each run and is the robust number.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/certify.py --sizes 64 128 --n 100
    .venv/bin/python benchmarks/certify.py --device cuda --sizes 64 128 256 --n 100 1000
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

from robustseg.certify import certify, segcertify
from robustseg.engine import build_model, resolve_device
from robustseg.engine.microbatch import MicroBatcher, estimate_bytes, parse_memory
from robustseg.models import unchecked_inputs


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(run: Callable[[], Any], device: torch.device) -> float:
    _sync(device)
    start = time.perf_counter()
    run()
    _sync(device)
    return time.perf_counter() - start


def _forwards(model: torch.nn.Module, images: torch.Tensor, total: int, batch: int) -> None:
    """``total`` forward passes per image on noisy copies, in batches of ``batch``."""
    with torch.no_grad(), unchecked_inputs(model):
        for image in images:
            for start in range(0, total, batch):
                size = min(batch, total - start)
                noisy = image + 0.25 * torch.randn((size, *image.shape), device=image.device)
                model(noisy).argmax(dim=1)


class ForwardClock:
    """Seconds spent inside the model's forward passes (hooks on the top module)."""

    def __init__(self, model: torch.nn.Module, device: torch.device) -> None:
        self.seconds, self.device, self._start = 0.0, device, 0.0
        model.register_forward_pre_hook(lambda *_: self._begin())
        model.register_forward_hook(lambda *_: self._end())

    def _begin(self) -> None:
        _sync(self.device)
        self._start = time.perf_counter()

    def _end(self) -> None:
        _sync(self.device)
        self.seconds += time.perf_counter() - self._start


def _memory(model: Any, images: torch.Tensor, args: argparse.Namespace, n: int) -> str:
    """Micro-batch sizes and peak memory of one certification under ``--max-memory``."""
    batchers: list[MicroBatcher] = []

    class Recording(MicroBatcher):
        def __init__(self, *a: Any, **k: Any) -> None:
            super().__init__(*a, **k)
            batchers.append(self)

    device = images.device
    original, segcertify.MicroBatcher = segcertify.MicroBatcher, Recording  # type: ignore[misc]
    try:
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        certify(model, images[:1], sigma=0.25, n0=args.n0, n=n, alpha=0.001, radius=0.0,
                max_memory=args.max_memory)  # fmt: skip
    finally:
        segcertify.MicroBatcher = original  # type: ignore[misc]
    sizes = sorted(set(batchers[0].sizes))
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device)
        return f"micro-batches {sizes}, peak {peak / 2**20:.0f} MiB (measured)"
    per_sample = estimate_bytes(model, images[:1])
    return f"micro-batches {sizes}, peak ~{max(sizes) * per_sample / 2**20:.0f} MiB (estimated)"


def bench(size: int, n: int, args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    """Time certification and its forward passes at one image size and ``n``."""
    model = build_model("segformer", variant="b0", num_classes=args.classes, seed=0)
    model = model.to(device).eval()
    images = torch.rand(args.images, 3, size, size, generator=torch.Generator().manual_seed(0))
    images = images.to(device)
    kwargs: dict[str, Any] = {
        "sigma": 0.25,
        "n0": args.n0,
        "n": n,
        "alpha": 0.001,
        "radius": [0.0, 0.25],
    }
    total = args.n0 + n

    clock = ForwardClock(model, device)
    outside: list[float] = []

    def run_certify() -> None:
        before = clock.seconds
        seconds = _timed(
            lambda: certify(model, images, batch_size=args.batch_size, **kwargs), device
        )
        outside.append((seconds - (clock.seconds - before)) / seconds)

    def run_forwards() -> None:
        _forwards(model, images, total, args.batch_size)

    run_forwards()  # warm-up (allocator, kernels)
    times: dict[str, list[float]] = {"certify": [], "forwards": []}
    for _ in range(args.repeats):
        times["forwards"].append(_timed(run_forwards, device))
        times["certify"].append(_timed(run_certify, device))
    times["outside"] = outside
    best = {k: min(v) for k, v in times.items()}
    memory = _memory(model, images, args, n) if args.max_memory else ""
    best["outside"] = sum(outside) / len(outside)  # a share, robust to a busy machine
    ratio = best["certify"] / best["forwards"]
    return {"size": size, "n": n, **best, "ratio": ratio, "memory": memory}


def main() -> None:
    """Parse the options, run every size and n, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--n", type=int, nargs="+", default=[100])
    parser.add_argument("--n0", type=int, default=10)
    parser.add_argument("--images", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--classes", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-memory", default="256MiB", help="budget for the memory column")
    args = parser.parse_args()
    parse_memory(args.max_memory, "--max-memory")
    device = resolve_device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"device {name}, threads {torch.get_num_threads()}, SegFormer-B0, n0 {args.n0}, "
          f"batch {args.batch_size}, {args.images} images, best of {args.repeats}")  # fmt: skip
    print("| size | n | n0+n forwards s/img | certify s/img | ratio | certify outside forwards |"
          " under max_memory |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for n in args.n:
        for size in args.sizes:
            row = bench(size, n, args, device)
            per = {k: row[k] / args.images for k in ("forwards", "certify")}
            cells = [f"{per['forwards']:.3f}", f"{per['certify']:.3f}", f"{row['ratio']:.3f}x",
                     f"{100 * row['outside']:.1f} %"]  # fmt: skip
            memory = f"{args.max_memory}: {row['memory']}"
            print(f"| {size} | {n} | {' | '.join(cells)} | {memory} |", flush=True)


if __name__ == "__main__":
    main()
