"""Sharded evaluation throughput: 2 gloo processes vs 1 process, on the same PGD evaluation.

One workload (SegFormer-B0 by default, ``--images`` synthetic-indoor test
images of ``--size`` px, PGD ``--steps`` steps, eval batch ``--batch``) is evaluated

1. by one process with 1 thread,
2. by one process with 2 threads (intra-op parallelism: the same two cores, used the
   other way),
3. by 2 processes with 1 thread each (``torch.distributed``, gloo, sharded
   :func:`robustseg.engine.evaluate`),

and the images per second and the ratios are printed. The distributed time is rank 0's
wall time from a barrier to the gathered result (process start-up and model building are
not counted: they happen once per job, not per evaluation); each configuration runs
``--repeats`` times and the best time is kept. The distributed result is checked to be
identical (per-image confusion matrices) to the single-process one.

Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/distributed.py
    .venv/bin/python benchmarks/distributed.py --images 32 --size 96 --steps 5

Expected scaling. On CPU, two 1-thread processes on two free cores should approach 2x one
1-thread process (the shards are independent; the only communication is one gather of
``[N, C, C]`` int64 matrices at the end) and beat one 2-thread process, whose intra-op
parallelism on small convolutions is far from linear; with shared or busy cores the gain
shrinks accordingly. On GPUs (NCCL, one process per GPU with ``torchrun
--nproc-per-node G``) an attacked evaluation is compute-bound and embarrassingly parallel,
so throughput scales almost linearly with G (expect >= 0.9 G for PGD-10 on SegFormer-b0
at 512 px with batches that fill each GPU); the gather costs microseconds. Shards are runs
of whole batches, so the imbalance is at most one batch: use at least a few batches per
GPU (``N >= 4 * G * batch``) for the last rank not to dominate.
"""

from __future__ import annotations

import argparse
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
import torch.multiprocessing as mp

from robustseg import ATTACKS, DATASETS
from robustseg.engine import build_model, distributed, evaluate


def _workload(args: argparse.Namespace) -> tuple[Any, Any, Any]:
    data = DATASETS.create(
        "synthetic-indoor", split="test", image_size=args.size, num_items=args.images, seed=0
    )
    from robustseg.bench.splits import InMemoryDataset

    data = InMemoryDataset.from_dataset(data)
    model = build_model("segformer", variant=args.variant, num_classes=data.num_classes, seed=0)
    attack = ATTACKS.create("pgd", eps=0.01, steps=args.steps, seed=0)
    return model, data, attack


def _timed(args: argparse.Namespace, model: Any, data: Any, attack: Any) -> tuple[float, Any]:
    best = float("inf")
    result = None
    for _ in range(args.repeats):
        distributed.barrier()
        start = time.perf_counter()
        result = evaluate(model, data, attack=attack, batch_size=args.batch, device="cpu")
        best = min(best, time.perf_counter() - start)
    assert result is not None
    return best, result.per_image_confusion


def _rank(rank: int, port: int, args: argparse.Namespace, out: str) -> None:
    os.environ.update(
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE="2",
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    torch.set_num_threads(1)
    distributed.init()
    model, data, attack = _workload(args)
    seconds, matrices = _timed(args, model, data, attack)
    if rank == 0:
        torch.save({"seconds": seconds, "matrices": matrices}, Path(out) / "rank0.pt")
    distributed.destroy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=32)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--variant", default="b0")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    model, data, attack = _workload(args)
    evaluate(model, data, batch_size=args.batch, device="cpu")  # warm-up
    times: dict[str, float] = {}
    torch.set_num_threads(1)
    times["1 process x 1 thread"], reference = _timed(args, model, data, attack)
    torch.set_num_threads(2)
    times["1 process x 2 threads"], again = _timed(args, model, data, attack)
    torch.set_num_threads(1)

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = int(sock.getsockname()[1])
    with tempfile.TemporaryDirectory() as out:
        mp.start_processes(_rank, args=(port, args, out), nprocs=2, join=True, start_method="spawn")
        shard = torch.load(Path(out) / "rank0.pt", weights_only=False)
    times["2 processes x 1 thread (gloo)"] = shard["seconds"]

    print(
        f"workload: segformer-{args.variant}, {args.images} images of {args.size} px, "
        f"PGD-{args.steps}, batch {args.batch}, best of {args.repeats}; "
        f"{os.cpu_count()} CPU cores"
    )
    base = times["1 process x 1 thread"]
    for name, seconds in times.items():
        print(
            f"  {name:30s} {seconds:7.2f} s  {args.images / seconds:6.2f} img/s  "
            f"speed-up vs 1x1: {base / seconds:4.2f}x"
        )
    two = times["2 processes x 1 thread (gloo)"]
    print(f"  2x1 processes vs 1x2 threads: {times['1 process x 2 threads'] / two:4.2f}x")
    exact = torch.equal(shard["matrices"], reference)
    print(f"  distributed result identical to one process: {exact}")
    print(f"  1-thread and 2-thread results identical: {torch.equal(again, reference)}")


if __name__ == "__main__":
    main()
