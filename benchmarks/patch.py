"""Seconds per EOT step of the ``patch`` attack against one forward + one backward.

One batch (default 4 x 3 x 128 x 128 synthetic-indoor scenes) and a SegFormer of mit-b0
size (random weights: the cost does not depend on them). Two loops run side by side, their
repeats interleaved so that load changes hit both alike, and the medians are compared:

- patch: ``attack.fit(model, [(images, labels)], steps=n)`` divided by ``n``: per step,
  the EOT draws, the kornia warp of the patch onto every scene (homography, blur, noise,
  clipping to the free space), one forward, one backward to the patch and the Adam step,
  plus the batch checks fit makes;
- floor: one forward and one backward to the input (``autograd.grad`` of the
  cross-entropy), parameters frozen as during an attack, nothing else.

Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/patch.py
    .venv/bin/python benchmarks/patch.py --device cuda --batch 8 --size 224

Target (issue 17): patch step <= 1.2 x the floor (the warps must be cheap).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
import torch.nn.functional as F

from robustseg import ATTACKS, DATASETS, MODELS
from robustseg.attacks.forward import attack_guard


def _batch(size: int, batch: int, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    data = DATASETS.create("synthetic-indoor", split="train", image_size=size, num_items=batch)
    images = torch.stack([data[i][0] for i in range(batch)]).to(device)
    labels = torch.stack([data[i][1] for i in range(batch)]).to(device)
    return images, labels


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _timed(run: Callable[[], object], device: str) -> float:
    _sync(device)
    start = time.perf_counter()
    run()
    _sync(device)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=5, help="steps per timed run")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--area", type=float, default=0.05)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = MODELS.create("segformer", num_classes=2, variant="b0").to(args.device).eval()
    images, labels = _batch(args.size, args.batch, args.device)
    attack = ATTACKS.create("patch", area=args.area, steps=args.steps, seed=0)

    def patch_run() -> None:
        attack.fit(model, [(images, labels)], steps=args.steps)

    def floor_run() -> None:
        with attack_guard(model):
            for _ in range(args.steps):
                x = images.clone().requires_grad_(True)
                loss = F.cross_entropy(model(x), labels, ignore_index=255)
                torch.autograd.grad(loss, x)

    patch_run(), floor_run()  # warm-up
    times: dict[str, list[float]] = {"patch": [], "floor": []}
    for repeat in range(args.repeats):
        order = [("patch", patch_run), ("floor", floor_run)]
        for name, run in order if repeat % 2 == 0 else order[::-1]:
            times[name].append(_timed(run, args.device) / args.steps)
    medians = {name: statistics.median(values) for name, values in times.items()}
    result = {
        "device": args.device,
        "batch": [args.batch, 3, args.size, args.size],
        "area": args.area,
        "threads": torch.get_num_threads(),
        "seconds_per_step": medians,
        "ratio_patch_to_floor": medians["patch"] / medians["floor"],
        "target": 1.2,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
