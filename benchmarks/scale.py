"""Cost per image against resolution: robustseg against a hand-written loop doing the same passes.

For each model (SegFormer-B0, DeepLabV3), resolution and task it prints seconds per image,
peak memory, and the ratio of robustseg's time to a plain PyTorch loop doing the same
forward/backward passes:

- ``clean``: :func:`robustseg.engine.evaluate` (DataLoader, scoring included) against
  ``model(x).argmax(1)`` under ``no_grad``;
- ``pgd10``: ``evaluate`` under PGD-10 (L-inf, eps 0.01) against a hand PGD loop (random
  start, 10 sign steps of the CE gradient, projection) and the final forward;
- ``at`` / ``hidden-at``: one optimiser step of the defense (``Defense.loss``: its PGD-3
  attack in eval mode, the train-mode loss, backward, SGD) against a hand loop; the hand
  hidden-at taps the same encoder modules with plain forward hooks and adds their MSE.

Peak memory: on CUDA ``torch.cuda.max_memory_allocated`` during the run minus what was
allocated before; on CPU the process's peak resident memory during the run (Linux
``VmHWM``, reset through ``/proc/self/clear_refs`` before each run), which includes the
model, torch and the allocator's cache, so CPU ratios of memory mean little.

The exponent is the slope of log(seconds per image) against log(pixels) between the
smallest and largest resolution run (1 = cost grows as the pixel count).

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/scale.py                 # 64, 128 px, CPU
    .venv/bin/python benchmarks/scale.py --large --device cuda             # 64 .. 512 px
    .venv/bin/python benchmarks/scale.py --sizes 128,256 --models deeplabv3 --json out.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
import torch.nn.functional as F

from robustseg import ATTACKS, DATASETS, DEFENSES
from robustseg.engine import build_model, evaluate, resolve_device

EPS = 0.01
MODELS = {
    "segformer-b0": ("segformer", {"variant": "b0"}),
    "deeplabv3": ("deeplabv3", {}),
}
TASKS = ("clean", "pgd10", "at", "hidden-at")


# ---------------------------------------------------------------------- hand-written loops
def _ce(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    return F.cross_entropy(logits, labels, ignore_index=255)


def hand_pgd(model: Any, x: torch.Tensor, y: torch.Tensor, steps: int) -> torch.Tensor:
    """Plain L-inf PGD: random start, ``steps`` sign steps of 2.5 eps / steps, projection."""
    alpha = 2.5 * EPS / steps
    adv = (x + torch.empty_like(x).uniform_(-EPS, EPS)).clamp(0, 1)
    for _ in range(steps):
        adv.requires_grad_(True)
        grad = torch.autograd.grad(_ce(model(adv), y), adv)[0]
        adv = adv.detach() + alpha * grad.sign()
        adv = torch.min(torch.max(adv, x - EPS), x + EPS).clamp(0, 1)
    return adv.detach()


def hand_clean(model: Any, x: torch.Tensor, y: torch.Tensor) -> None:
    model.eval()
    with torch.no_grad():
        model(x).argmax(1)


def hand_attack(model: Any, x: torch.Tensor, y: torch.Tensor) -> None:
    model.eval()
    adv = hand_pgd(model, x, y, 10)
    with torch.no_grad():
        model(adv).argmax(1)


def _encoder_modules(model: Any) -> list[torch.nn.Module]:
    modules = dict(model.named_modules())
    paths = {tap.path for name, tap in model.layer_aliases().items() if name.startswith("encoder")}
    return [modules[path] for path in sorted(paths)]


def _tensors(output: Any) -> list[torch.Tensor]:
    if isinstance(output, torch.Tensor):
        return [output]
    items = output.values() if isinstance(output, dict) else output
    return (
        [t for t in items if isinstance(t, torch.Tensor)]
        if isinstance(items, (list, tuple))
        else []
    )


def hand_train(model: Any, x: torch.Tensor, y: torch.Tensor, opt: Any, hidden: bool) -> None:
    model.eval()
    adv = hand_pgd(model, x, y, 3)
    model.train()
    if not hidden:
        loss = _ce(model(adv), y)
    else:
        store: list[torch.Tensor] = []
        hooks = [
            m.register_forward_hook(lambda _m, _i, out: store.extend(_tensors(out)))
            for m in _encoder_modules(model)
        ]
        try:
            ce_clean = _ce(model(x), y)
            clean = [t.detach() for t in store]
            store.clear()
            ce_adv = _ce(model(adv), y)
        finally:
            for hook in hooks:
                hook.remove()
        mse = sum(F.mse_loss(a, c) for a, c in zip(store, clean, strict=True))
        loss = 0.5 * ce_clean + 0.5 * ce_adv + mse
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


# ---------------------------------------------------------------------- robustseg's paths
def robustseg_task(task: str, model: Any, data: Any, batch: int, device: Any) -> Callable[[], None]:
    """The robustseg run of ``task`` on ``data`` (one batch)."""
    if task in ("clean", "pgd10"):
        attack = ATTACKS.create("pgd", eps=EPS, steps=10, seed=0) if task == "pgd10" else None
        return lambda: evaluate(model, data, attack=attack, batch_size=batch, device=device)
    defense = DEFENSES.create(task, attack={"name": "pgd", "eps": EPS, "steps": 3})
    opt = torch.optim.SGD(model.parameters(), lr=1e-4, momentum=0.9)
    images, labels = _batch(data, device)

    def step() -> None:
        loss, _ = defense.loss(model, images, labels, sample_ids=list(range(len(data))))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def hand_task(task: str, model: Any, data: Any, device: Any) -> Callable[[], None]:
    images, labels = _batch(data, device)
    if task == "clean":
        return lambda: hand_clean(model, images, labels)
    if task == "pgd10":
        return lambda: hand_attack(model, images, labels)
    opt = torch.optim.SGD(model.parameters(), lr=1e-4, momentum=0.9)
    return lambda: hand_train(model, images, labels, opt, task == "hidden-at")


def _batch(data: Any, device: Any) -> tuple[torch.Tensor, torch.Tensor]:
    items = [data[i] for i in range(len(data))]
    return (
        torch.stack([i for i, _ in items]).to(device),
        torch.stack([m for _, m in items]).to(device),
    )


# ---------------------------------------------------------------------- measuring
def _reset_peak(device: Any) -> int:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        return int(torch.cuda.memory_allocated(device))
    try:
        with open("/proc/self/clear_refs", "w") as handle:
            handle.write("5")
    except OSError:
        pass
    return 0


def _peak(device: Any, before: int) -> int:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        return int(torch.cuda.max_memory_allocated(device)) - before
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return 0


def measure(run: Callable[[], None], device: Any, repeats: int) -> tuple[float, int]:
    """Best-of-``repeats`` seconds (after one warm-up run) and the peak memory of a run."""
    run()
    times, peak = [], 0
    for _ in range(repeats):
        before = _reset_peak(device)
        start = time.perf_counter()
        run()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
        peak = max(peak, _peak(device, before))
    return min(times), peak


def bench(args: argparse.Namespace) -> list[dict[str, Any]]:
    device = resolve_device(args.device)
    rows = []
    for label in args.models:
        name, kwargs = MODELS[label]
        model = build_model(name, num_classes=2, seed=0, **kwargs).to(device)
        for size in args.sizes:
            data = DATASETS.create(
                "synthetic-indoor", split="test", image_size=size, num_items=args.batch_size
            )
            for task in args.tasks:
                ours = robustseg_task(task, model, data, args.batch_size, device)
                hand = hand_task(task, model, data, device)
                t_ours, m_ours = measure(ours, device, args.repeats)
                t_hand, m_hand = measure(hand, device, args.repeats)
                row = {
                    "model": label, "size": size, "task": task, "device": str(device),
                    "s_per_image": t_ours / args.batch_size,
                    "hand_s_per_image": t_hand / args.batch_size,
                    "ratio": t_ours / t_hand, "peak_mib": m_ours / 2**20,
                    "hand_peak_mib": m_hand / 2**20,
                }  # fmt: skip
                rows.append(row)
                print(
                    f"{label:13s} {size:5d} {task:10s} {row['s_per_image']:9.4f} "
                    f"{row['hand_s_per_image']:9.4f} {row['ratio']:6.2f} "
                    f"{row['peak_mib']:9.1f} {row['hand_peak_mib']:9.1f}",
                    flush=True,
                )
    return rows


def exponents(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Slope of log(seconds per image) vs log(pixels), smallest to largest size."""
    out = []
    for model in sorted({r["model"] for r in rows}):
        for task in TASKS:
            runs = sorted(
                (r["size"], r["s_per_image"])
                for r in rows
                if r["model"] == model and r["task"] == task
            )
            if len(runs) >= 2 and runs[0][0] != runs[-1][0]:
                (s0, t0), (s1, t1) = runs[0], runs[-1]
                slope = math.log(t1 / t0) / math.log((s1 * s1) / (s0 * s0))
                out.append({"model": model, "task": task, "from": s0, "to": s1, "exponent": slope})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="64,128", help="comma-separated resolutions")
    parser.add_argument("--large", action="store_true", help="run 64, 128, 256 and 512 px")
    parser.add_argument("--models", default=",".join(MODELS))
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--json", default=None, help="write the rows to this file")
    args = parser.parse_args()
    args.sizes = [64, 128, 256, 512] if args.large else [int(s) for s in args.sizes.split(",")]
    args.models = args.models.split(",")
    args.tasks = args.tasks.split(",")
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, batch {args.batch_size}")
    print(f"{'model':13s} {'px':>5s} {'task':10s} {'s/img':>9s} {'hand':>9s} {'ratio':>6s} "
          f"{'peak MiB':>9s} {'hand MiB':>9s}")  # fmt: skip
    rows = bench(args)
    slopes = exponents(rows)
    for item in slopes:
        print(f"exponent {item['model']} {item['task']} {item['from']}->{item['to']} px: "
              f"{item['exponent']:.2f}")  # fmt: skip
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"rows": rows, "exponents": slopes}, handle, indent=2)


if __name__ == "__main__":
    main()
