"""Throughput of automatic micro-batching against the largest batch that fits.

``evaluate(..., batch_size=N, max_memory=BUDGET)`` splits each batch of ``N`` images into
micro-batches sized from the cost of one image (see ``robustseg/engine/microbatch.py``).
This compares its images per second with ``evaluate(..., batch_size=K)``, where ``K`` is the
largest batch the budget holds (the micro-batch size the budget gives, run without a
budget), clean and under PGD-10: the overhead of probing and slicing (target: >= 90 %).

It also times the out-of-memory fallback: a model that raises ``torch.OutOfMemoryError`` for
batches above ``K`` (emulating a device that holds ``K`` images), evaluated with batches of
``N`` and no budget, so batches are halved until they fit; next to batches of ``K``.

The budget is ``K`` times the estimated cost of one image (on CUDA the measured one), so
the same ``K`` is compared on every device.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/microbatch.py            # 64 px, K = 4, CPU
    .venv/bin/python benchmarks/microbatch.py --device cuda --image-size 512 --fit 8 --batch-size 64
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

from robustseg import ATTACKS, DATASETS
from robustseg.engine import build_model, evaluate, resolve_device
from robustseg.engine.microbatch import estimate_bytes
from robustseg.models import SegModel


class FitsOnly(SegModel):
    """The model, raising a real ``torch.OutOfMemoryError`` for batches above ``limit``."""

    def __init__(self, inner: SegModel, limit: int) -> None:
        super().__init__(
            inner.num_classes, mean=inner.mean.flatten().tolist(), std=inner.std.flatten().tolist()
        )
        self.inner, self.limit = inner, limit

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        if x_normalized.shape[0] > self.limit:
            raise torch.OutOfMemoryError(f"a batch of {x_normalized.shape[0]} does not fit")
        return self.inner.predict(x_normalized)


def _one_image_bytes(model: SegModel, data: Any, device: torch.device, attack: Any) -> float:
    if device.type != "cuda":
        return float(estimate_bytes(model, data[0][0][None].to(device)))
    torch.cuda.synchronize(device)
    before = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    evaluate(model, torch.utils.data.Subset(data, [0]), attack=attack, device=device)
    return float(torch.cuda.max_memory_allocated(device) - before)


def _throughput(repeats: int, **kwargs: Any) -> float:
    """Best images per second over ``repeats`` evaluations (after a warm-up)."""
    evaluate(**kwargs)
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        result = evaluate(**kwargs)
        best = max(best, result.n_images / (time.perf_counter() - start))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", default="b0", help="segformer variant")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--images", type=int, default=24)
    parser.add_argument("--batch-size", type=int, default=24, help="N: the batch asked for")
    parser.add_argument("--fit", type=int, default=4, help="K: the images the budget holds")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--device", default="auto")
    args = parser.parse_args()
    device = resolve_device(args.device)
    data = DATASETS.create(
        "synthetic-indoor", split="test", image_size=args.image_size, num_items=args.images
    )
    model = build_model("segformer", variant=args.variant, num_classes=2, seed=0).to(device)
    print(
        f"segformer-{args.variant}, {args.images} images of {args.image_size} px, N = "
        f"{args.batch_size}, K = {args.fit}, {device}, threads {torch.get_num_threads()}"
    )
    for task in ("clean", "pgd10"):
        attack = ATTACKS.create("pgd", eps=0.01, steps=10, seed=0) if task == "pgd10" else None
        budget = int(args.fit * _one_image_bytes(model, data, device, attack) * 1.05)
        if device.type == "cuda":  # the budget counts what is allocated already (the model)
            budget += torch.cuda.memory_allocated(device)
        common = {"dataset": data, "attack": attack, "device": device}
        fits = _throughput(args.repeats, model=model, batch_size=args.fit, **common)
        auto = _throughput(
            args.repeats, model=model, batch_size=args.batch_size, max_memory=budget, **common
        )
        fallback = _throughput(
            args.repeats, model=FitsOnly(model, args.fit), batch_size=args.batch_size, **common
        )
        print(
            f"{task:6s} batch K: {fits:8.2f} img/s | micro-batched (budget "
            f"{budget / 2**20:.1f} MiB): {auto:8.2f} img/s = {auto / fits:6.1%} | OOM "
            f"fallback: {fallback:8.2f} img/s = {fallback / fits:6.1%}",
            flush=True,
        )


if __name__ == "__main__":
    main()
