"""The bench runner's own cost, as ratios measured side by side in one run.

1. Grid overhead: wall time of a whole ``run_bench`` against the sum of the training and
   evaluation work it timed inside (engine ``train`` / ``evaluate`` calls). The rest is the
   runner's own cost: building datasets, hashing, the cache, reports, plots, report.html.
2. Clean cell: ``robustseg.engine.evaluate`` with no attack (what a clean bench cell runs)
   against a bare inference loop (forward + argmax + confusion matrix) over the same
   in-memory test set and batch size, interleaved, median of repeats.

3. ``as-is`` grid overhead: wall time of a whole ``run_bench`` over models evaluated as they
   are (defense ``as-is``: no training) against the sum of the evaluations inside it.

4. No-op rerun: wall time of ``robustseg bench --quick`` (a fresh process, as a user runs
   it) on a finished output directory against the first run that filled it.

Targets: ratios 1, 2 and 3 <= 1.05; ratio 4 < 0.10.

    .venv/bin/python benchmarks/bench_overhead.py [--repeats 7] [--image-size 64] [--skip-noop]
        [--as-is-size 128] [--as-is-images 64]

Check ``uptime`` first: another process on the cores distorts single runs (ratios much less).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.bench.splits import InMemoryDataset, build_split
from robustseg.engine import build_model, evaluate
from robustseg.metrics import ConfusionMatrix


def grid_overhead(image_size: int) -> tuple[float, float, float]:
    """(total s, train + eval s, ratio) of a small real grid."""
    with tempfile.TemporaryDirectory() as tmp:
        config = BenchConfig(
            out=Path(tmp) / "out",
            image_size=image_size,
            max_train_items=32,
            max_test_items=32,
            epochs=2,
            models=(ComponentSpec("segformer", {"variant": "tiny"}),),
            defenses=(ComponentSpec("none"), ComponentSpec("at")),
            attacks=(ComponentSpec("pgd", {"steps": 5}),),
            eps=(0.0, 0.01, 0.03),
            train={"batch_size": 8},
        )
        results = run_bench(config, progress=False)
        total = results.seconds["total"]
        work = results.seconds["train"] + results.seconds["eval"]
        return total, work, total / work


def as_is_overhead(image_size: int, images: int) -> tuple[float, float, float]:
    """(total s, evaluation s, ratio) of an ``as-is`` grid: two models, no training, PGD-10
    and FGSM at two eps on ``images`` test images. The rest of the total is building each
    model, writing and reading its checkpoint once, the cache and the reports: a fixed cost
    that a grid of a few seconds of evaluation does not hide."""
    with tempfile.TemporaryDirectory() as tmp:
        config = BenchConfig(
            out=Path(tmp) / "out",
            image_size=image_size,
            max_test_items=images,
            models=(
                ComponentSpec("segformer", {"variant": "b0"}),
                ComponentSpec("deeplabv3"),
            ),
            defenses=(ComponentSpec("as-is"),),
            attacks=(ComponentSpec("pgd", {"steps": 10}), ComponentSpec("fgsm")),
            eps=(0.0, 0.01, 0.03),
        )
        results = run_bench(config, progress=False)
        total = results.seconds["total"]
        return total, results.seconds["eval"], total / results.seconds["eval"]


def clean_cell(image_size: int, repeats: int, batch_size: int = 32) -> tuple[float, float, float]:
    """(evaluate s, bare loop s, ratio), medians over interleaved repeats."""
    config = BenchConfig(image_size=image_size, max_test_items=128)
    test_set = InMemoryDataset.from_dataset(build_split(config, "test", train=False))
    model = build_model("segformer", variant="b0", num_classes=test_set.num_classes, seed=0).eval()

    def bare() -> None:
        matrix = ConfusionMatrix(test_set.num_classes)
        with torch.inference_mode():
            for start in range(0, len(test_set), batch_size):
                images = test_set.images[start : start + batch_size]
                masks = test_set.masks[start : start + batch_size]
                matrix.update(model(images).argmax(1), masks)

    def engine() -> None:
        evaluate(model, test_set, batch_size=batch_size, device="cpu", progress=False)

    engine()  # warm-up (allocator, kernels)
    bare()
    timings: dict[str, list[float]] = {"engine": [], "bare": []}
    for _ in range(repeats):
        for name, fn in (("engine", engine), ("bare", bare)):
            t0 = time.perf_counter()
            fn()
            timings[name].append(time.perf_counter() - t0)
    e, b = statistics.median(timings["engine"]), statistics.median(timings["bare"])
    return e, b, e / b


def noop_rerun() -> tuple[float, float, float]:
    """(first run s, no-op rerun s, ratio) of ``robustseg bench --quick`` in fresh processes."""
    with tempfile.TemporaryDirectory() as tmp:
        command = [sys.executable, "-m", "robustseg", "bench", "--quick", "--out", tmp]
        seconds = []
        for _ in range(2):
            t0 = time.perf_counter()
            done = subprocess.run([*command, "--no-progress"], capture_output=True, text=True)
            seconds.append(time.perf_counter() - t0)
            if done.returncode != 0:
                raise SystemExit(f"robustseg bench --quick failed:\n{done.stderr}")
        return seconds[0], seconds[1], seconds[1] / seconds[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--as-is-size", type=int, default=128, help="the as-is grid's images")
    parser.add_argument("--as-is-images", type=int, default=64, help="its test images")
    parser.add_argument("--skip-noop", action="store_true", help="skip the --quick runs")
    args = parser.parse_args()
    print(f"load average: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    e, b, r = clean_cell(args.image_size, args.repeats)
    print(f"clean cell: evaluate {e:.3f} s vs bare inference loop {b:.3f} s -> {r:.3f}x")
    total, work, ratio = grid_overhead(32)
    print(f"grid: total {total:.1f} s vs training + evaluation {work:.1f} s -> {ratio:.3f}x")
    total, work, ratio = as_is_overhead(args.as_is_size, args.as_is_images)
    print(f"as-is grid: total {total:.1f} s vs its evaluations {work:.1f} s -> {ratio:.3f}x")
    if not args.skip_noop:
        first, again, share = noop_rerun()
        print(f"no-op rerun: bench --quick {first:.1f} s, rerun {again:.1f} s -> {share:.3f}x")


if __name__ == "__main__":
    main()
