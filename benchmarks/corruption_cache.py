"""What a shared CorruptionCache saves when several models are scored under corruptions.

Two SegFormer-B0 models (random weights) on synthetic-indoor test images: the second model's
``evaluate_corruptions`` timed without a cache and with the cache the first model filled,
interleaved over ``--repeats`` rounds after a warm-up (medians), plus the corrupting alone.
Prints the seconds and the ratio cached / uncached, and checks that both give the same numbers.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/corruption_cache.py
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/corruption_cache.py --size 96x128
"""

from __future__ import annotations

import argparse
import statistics
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="48", help="SIDE or HxW pixels")
    parser.add_argument("--images", type=int, default=16)
    parser.add_argument("--severities", type=int, nargs="+", default=[3])
    parser.add_argument("--corruptions", nargs="+", default=None, help="default: all")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    import torch

    from robustseg import DATASETS
    from robustseg.corruptions import CORRUPTIONS, evaluate_corruptions
    from robustseg.corruptions.cache import CorruptionCache
    from robustseg.engine import build_model

    size = tuple(int(v) for v in args.size.lower().split("x"))
    image_size = size[0] if len(size) == 1 else size
    data = DATASETS.create(
        "synthetic-indoor", split="test", image_size=image_size, num_items=args.images
    )
    names = args.corruptions or CORRUPTIONS.list()
    first, second = (
        build_model("segformer", variant="b0", num_classes=2, seed=s).eval() for s in (0, 1)
    )
    options = {"batch_size": args.images, "device": "cpu"}

    def run(model: torch.nn.Module, cache: CorruptionCache | None) -> tuple[float, dict]:
        start = time.perf_counter()
        res = evaluate_corruptions(model, data, names, args.severities, cache=cache, **options)
        return time.perf_counter() - start, res.to_dict()

    images = torch.stack([data[i][0] for i in range(len(data))])
    ids = list(range(len(data)))
    run(second, None)  # warm-up: imports, first-call allocations
    plain, cached, corrupting = [], [], []
    for _ in range(args.repeats):
        seconds, expected = run(second, None)
        plain.append(seconds)
        cache = CorruptionCache()
        run(first, cache)  # fills the cache
        seconds, got = run(second, cache)
        cached.append(seconds)
        assert got == expected, "the cache changed a number"
        start = time.perf_counter()
        for name in names:
            corruption = CORRUPTIONS.create(name)
            for severity in args.severities:
                corruption(images, severity, seed=0, sample_ids=ids)
        corrupting.append(time.perf_counter() - start)
    a, b, c = (statistics.median(v) for v in (plain, cached, corrupting))
    cells = len(names) * len(args.severities)
    print(
        f"{cells} (corruption, severity) cells, {args.images} images at {args.size} px, "
        f"torch threads {torch.get_num_threads()}, median of {args.repeats}:"
    )
    print(f"  second model, no cache:     {a:8.2f} s")
    print(f"  second model, shared cache: {b:8.2f} s  ({b / a:.3f}x; the same numbers)")
    print(f"  corrupting alone:           {c:8.2f} s  ({c / a:.0%} of the uncached evaluation)")


if __name__ == "__main__":
    main()
