"""Seconds per PGD step: robustseg's ``pgd`` vs a hand-written loop vs ``torchattacks.PGD``.

For each model (a SegFormer of mit-b0 size and a DeepLabV3 with a ResNet-18 encoder) and
one batch (default 4 x 3 x 128 x 128), the three implementations run the same attack
(L-inf, eps 0.01, ``--steps`` steps, random start) side by side: the repeats are
interleaved (robustseg, floor, torchattacks, then floor, torchattacks, robustseg, ...) so
that load changes hit all three alike, and the medians are compared. On a loaded machine
``--threads 1`` gives steadier numbers than oversubscribed OpenMP threads.

- robustseg: ``ATTACKS.create("pgd", ...)(model, images, labels)``; the time includes
  everything the call does (validation, first-forward checks, the guard).
- floor: the minimal loop, one forward and one backward to the input per step
  (``autograd.grad``, sign step, projection, clip), nothing else.
- torchattacks: ``torchattacks.PGD(model, ...)(images, labels)`` (robustseg models return
  plain logits, so torchattacks takes them as they are).

Peak memory per step must not grow with the number of steps: on CUDA the peak allocated
memory of a 20-step run is compared to a 5-step run; on CPU the peak resident set size
of each run (``VmHWM`` of ``/proc/self/status``, reset through ``/proc/self/clear_refs``;
``/proc/self/statm`` after the run where that is not allowed). tracemalloc does not see
torch's allocator.

With ``--apgd``, APGD (issue 16) on the same model and batch: seconds per APGD iteration
against a robustseg PGD step (interleaved repeats, medians; an APGD run of ``n`` iterations
makes ``n + 1`` forwards and ``n`` backwards), its peak memory at 5 and 20 iterations, and
per-image early stop on the undefended model: the labels are the model's own clean
predictions (every pixel correct, as a model that fits its data), the loss ``masked-ce``, the
eps ``--stop-eps`` (default 0.25, the large-eps check where images are fully fooled), and
the same APGD run is timed with and without ``early_stop``. With ``--sea``, the wall time of
one ``sea`` call at ``--sea-steps`` iterations per loss (default 300, SEA's budget) on a
SegFormer-B0 batch of ``--sea-batch`` x 3 x ``--sea-size`` x ``--sea-size`` (default 8 at
128 px); long on a CPU. With ``--stop-checkpoint``, ``sea``'s per-image early stop on a
trained model: the first ``--sea-batch`` test images of its data with their ground truth,
timed with and without ``early_stop`` at each eps of ``--stop-eps-list``.

Run::

    .venv/bin/python benchmarks/attacks.py                  # CPU, both models
    .venv/bin/python benchmarks/attacks.py --device cuda --batch 8 --size 224
    .venv/bin/python benchmarks/attacks.py --apgd --models segformer-b0 --steps 20
    .venv/bin/python benchmarks/attacks.py --sea --models segformer-b0 --device cuda

Targets (issue 3): robustseg <= 1.05 x the floor, and not slower than torchattacks.
Targets (issue 16): an APGD iteration <= 1.10 x a PGD step; early stop cuts the time on an
undefended model; peak memory does not grow with the iterations.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
import torch.nn.functional as F

from robustseg import ATTACKS, DATASETS, MODELS

MODELS_TO_RUN = {
    "segformer-b0": ("segformer", {"variant": "b0"}),
    "deeplabv3-r18": ("deeplabv3", {"encoder_name": "resnet18"}),
}


def handwritten_pgd(
    model: torch.nn.Module,
    images: torch.Tensor,
    labels: torch.Tensor,
    *,
    eps: float,
    alpha: float,
    steps: int,
    seed: int,
) -> torch.Tensor:
    """The floor: the least a PGD step can do."""
    gen = torch.Generator(device=images.device).manual_seed(seed)
    noise = torch.empty_like(images).uniform_(-eps, eps, generator=gen)
    adv = (images + noise).clamp(0, 1)
    for _ in range(steps):
        adv.requires_grad_(True)
        loss = F.cross_entropy(model(adv), labels, ignore_index=255)
        (grad,) = torch.autograd.grad(loss, adv)
        adv = adv.detach() + alpha * grad.sign()
        adv = torch.min(torch.max(adv, images - eps), images + eps).clamp(0, 1)
    return adv.detach()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _rss_bytes() -> int:
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) of this process; False where not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as handle:
            handle.write("5")
    except OSError:
        return False
    return True


def _peak_rss_bytes() -> int:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return _rss_bytes()


def _runners(
    model: torch.nn.Module, images: torch.Tensor, labels: torch.Tensor, steps: int, eps: float
) -> dict[str, Callable[[int], torch.Tensor]]:
    alpha = 2.5 * eps / steps
    runners: dict[str, Callable[[int], torch.Tensor]] = {}

    def robustseg(n: int) -> torch.Tensor:
        attack = ATTACKS.create("pgd", eps=eps, alpha=alpha, steps=n, seed=0)
        return attack(model, images, labels)

    def floor(n: int) -> torch.Tensor:
        return handwritten_pgd(model, images, labels, eps=eps, alpha=alpha, steps=n, seed=0)

    runners["robustseg"] = robustseg
    runners["floor"] = floor
    try:
        import torchattacks
    except ImportError:
        return runners
    ta_labels = labels.masked_fill(labels == 255, -100)

    def torchattacks_pgd(n: int) -> torch.Tensor:
        attack = torchattacks.PGD(model, eps=eps, alpha=alpha, steps=n)
        out: torch.Tensor = attack(images, ta_labels)
        return out

    runners["torchattacks"] = torchattacks_pgd
    return runners


def _peak_memory(
    run: Callable[[int], torch.Tensor], steps: int, device: torch.device
) -> tuple[float, float]:
    """(peak at 5 steps, peak at ``steps``) in MiB during the run: CUDA peak allocated, or
    the CPU peak RSS (VmHWM, reset before each run; the RSS after the run where the reset
    is not allowed)."""
    results = []
    for n in (5, steps):
        gc.collect()
        if device.type == "cuda":
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(device)
            run(n)
            _sync(device)
            results.append(torch.cuda.max_memory_allocated(device) / 2**20)
        else:
            exact = _reset_peak_rss()
            run(n)
            results.append((_peak_rss_bytes() if exact else _rss_bytes()) / 2**20)
    return results[0], results[1]


def _interleaved_medians(
    runners: dict[str, Callable[[int], torch.Tensor]],
    steps: int,
    repeats: int,
    device: torch.device,
) -> dict[str, float]:
    """Median seconds per iteration of each runner, repeats interleaved and rotated (so
    no implementation always runs first)."""
    times: dict[str, list[float]] = {key: [] for key in runners}
    order = list(runners.items())
    for repeat in range(repeats):
        shift = repeat % len(order)
        for key, run in order[shift:] + order[:shift]:
            _sync(device)
            start = time.perf_counter()
            run(steps)
            _sync(device)
            times[key].append((time.perf_counter() - start) / steps)
    return {key: statistics.median(values) for key, values in times.items()}


def _bench_batch(
    name: str, kwargs: dict[str, Any], batch: int, size: int, device: torch.device
) -> tuple[torch.nn.Module, torch.Tensor, torch.Tensor]:
    torch.manual_seed(0)
    model = MODELS.create(name, num_classes=2, **kwargs).to(device).eval()
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(batch, 3, size, size, generator=gen).to(device)
    labels = torch.randint(0, 2, (batch, size, size), generator=gen).to(device)
    labels[:, :8, :8] = 255
    return model, images, labels


def bench_model(
    label: str,
    name: str,
    kwargs: dict[str, Any],
    *,
    batch: int,
    size: int,
    steps: int,
    repeats: int,
    eps: float,
    device: torch.device,
) -> dict[str, Any]:
    """Time the three implementations on one model; returns medians, ratios, memory."""
    model, images, labels = _bench_batch(name, kwargs, batch, size, device)
    runners = _runners(model, images, labels, steps, eps)
    for run in runners.values():  # warm-up (allocator, oneDNN / cuDNN plans)
        run(2)
    _sync(device)
    medians = _interleaved_medians(runners, steps, repeats, device)
    memory = {key: _peak_memory(run, 20, device) for key, run in runners.items()}
    result: dict[str, Any] = {
        "model": label,
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "s_per_step": medians,
        "robustseg_over_floor": medians["robustseg"] / medians["floor"],
        "memory_mib_5_vs_20_steps": memory,
    }
    if "torchattacks" in medians:
        result["robustseg_over_torchattacks"] = medians["robustseg"] / medians["torchattacks"]
    return result


def bench_apgd(
    label: str,
    name: str,
    kwargs: dict[str, Any],
    *,
    batch: int,
    size: int,
    steps: int,
    repeats: int,
    eps: float,
    stop_eps: float,
    device: torch.device,
) -> dict[str, Any]:
    """APGD against PGD on one model and batch: time per iteration, memory, early stop."""
    model, images, labels = _bench_batch(name, kwargs, batch, size, device)

    def make(attack: str, **extra: Any) -> Callable[[int], torch.Tensor]:
        def run(n: int) -> torch.Tensor:
            return ATTACKS.create(attack, eps=eps, steps=n, seed=0, **extra)(model, images, labels)

        return run

    runners = {"pgd": make("pgd"), "apgd": make("apgd")}
    for run in runners.values():
        run(2)
    medians = _interleaved_medians(runners, steps, repeats, device)
    memory = _peak_memory(runners["apgd"], 20, device)
    with torch.no_grad():
        own = model(images).argmax(dim=1)  # labels the model gets all right
    stop = {}
    for early_stop in (False, True):
        attack = ATTACKS.create(
            "apgd", eps=stop_eps, steps=steps, seed=0, loss="masked-ce", early_stop=early_stop
        )
        _sync(device)
        start = time.perf_counter()
        adv = attack(model, images, own)
        _sync(device)
        stop[early_stop] = time.perf_counter() - start
    with torch.no_grad():
        fooled = (model(adv).argmax(dim=1) != own).flatten(1).float().mean(dim=1)
    return {
        "model": label,
        "s_per_iteration": medians,
        "apgd_over_pgd": medians["apgd"] / medians["pgd"],
        "apgd_memory_mib_5_vs_20_steps": memory,
        "early_stop_seconds": {"off": stop[False], "on": stop[True]},
        "early_stop_speedup": stop[False] / stop[True],
        "images_fully_fooled": int((fooled >= 1.0).sum()),
        "early_stop_eps": stop_eps,
        "batch": batch,
    }


def bench_sea(
    *, steps: int, batch: int, size: int, eps: float, device: torch.device
) -> dict[str, Any]:
    """The wall time of one ``sea`` call on SegFormer-B0."""
    model, images, labels = _bench_batch("segformer", {"variant": "b0"}, batch, size, device)
    attack = ATTACKS.create("sea", eps=eps, steps=steps, seed=0)
    _sync(device)
    start = time.perf_counter()
    attack(model, images, labels)
    _sync(device)
    seconds = time.perf_counter() - start
    return {"steps_per_loss": steps, "batch": batch, "size": size, "seconds": seconds}


def bench_trained_stop(
    checkpoint: str,
    *,
    steps: int,
    batch: int,
    eps: float,
    device: torch.device,
    data_spec: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Per-image early stop of ``sea`` on a trained model and real test images.

    The first ``batch`` test images of the data the checkpoint was trained on, their ground
    truth as labels (``data_spec``: ``{"name": DATASETS name, **arguments}`` where the
    checkpoint does not record its data, as a bench training's does not); the same ``sea``
    call (``steps`` per loss) timed with and without ``early_stop``; the images every valid
    pixel of which ends up fooled are counted.
    """
    from robustseg.datasets.checkpoint_data import checkpoint_data
    from robustseg.engine import load_model

    model, metadata = load_model(checkpoint, map_location=device)
    model.eval()
    if data_spec is None:  # the data the checkpoint records
        data = checkpoint_data(
            metadata,
            split="test",
            source=f"--stop-checkpoint {checkpoint}",
            dataset_option="--stop-data",
        ).dataset
    else:
        spec = dict(data_spec)
        data = DATASETS.create(spec.pop("name"), split="test", **spec)
    items = [data[i] for i in range(min(batch, len(data)))]
    images = torch.stack([image for image, _ in items]).to(device)
    labels = torch.stack([mask for _, mask in items]).to(device)
    seconds, adv = {}, images
    for early_stop in (False, True):
        attack = ATTACKS.create("sea", eps=eps, steps=steps, seed=0, early_stop=early_stop)
        _sync(device)
        start = time.perf_counter()
        adv = attack(model, images, labels)
        _sync(device)
        seconds[early_stop] = time.perf_counter() - start
    with torch.no_grad():
        wrong = model(adv).argmax(dim=1) != labels
    valid = labels != 255
    fooled = [bool(wrong[i][valid[i]].all()) for i in range(len(items))]
    return {
        "checkpoint": checkpoint,
        "eps": eps,
        "steps_per_loss": steps,
        "batch": len(items),
        "size": list(images.shape[-2:]),
        "seconds": {"off": seconds[False], "on": seconds[True]},
        "speedup": seconds[False] / seconds[True],
        "images_fully_fooled": sum(fooled),
    }


def _print_apgd(result: dict[str, Any], device: torch.device) -> None:
    s = result["s_per_iteration"]
    kind = "peak CUDA MiB" if device.type == "cuda" else "peak RSS MiB"
    mem5, mem20 = result["apgd_memory_mib_5_vs_20_steps"]
    stop = result["early_stop_seconds"]
    print(
        f"\n{result['model']}: seconds per iteration (median): "
        f"PGD {s['pgd']:.4f}, APGD {s['apgd']:.4f}"
    )
    print(
        f"  apgd / pgd = {result['apgd_over_pgd']:.3f}   "
        f"APGD {kind} after 5 / 20 steps: {mem5:.0f} / {mem20:.0f}"
    )
    print(
        f"  early stop (masked-ce, eps {result['early_stop_eps']:g}, labels = own predictions): "
        f"{stop['off']:.2f} s off, {stop['on']:.2f} s on "
        f"(x{result['early_stop_speedup']:.2f}; {result['images_fully_fooled']} of "
        f"{result['batch']} images fully fooled)"
    )


def main() -> None:
    """Parse arguments, run the benchmark, print a table (and JSON with ``--json``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--eps", type=float, default=0.01)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--models", default=",".join(MODELS_TO_RUN))
    parser.add_argument("--json", action="store_true", help="also print the results as JSON")
    parser.add_argument("--apgd", action="store_true", help="also time APGD against PGD")
    parser.add_argument("--stop-eps", type=float, default=0.25, help="eps of the early-stop part")
    parser.add_argument("--sea", action="store_true", help="also time one sea call (long)")
    parser.add_argument("--sea-steps", type=int, default=300, help="sea iterations per loss")
    parser.add_argument("--sea-batch", type=int, default=8)
    parser.add_argument("--sea-size", type=int, default=128)
    parser.add_argument("--skip-pgd", action="store_true", help="leave out the PGD comparison")
    parser.add_argument(
        "--stop-checkpoint",
        default=None,
        help="also time sea's early stop on this trained checkpoint's test images "
        "(--sea-steps per loss, --sea-batch images, at each of --stop-eps-list)",
    )
    parser.add_argument("--stop-eps-list", default="0.03,0.25")
    parser.add_argument(
        "--stop-data",
        default=None,
        help='the checkpoint\'s data as JSON, e.g. \'{"name": "camvid", "root": '
        '"../shared/data/camvid", "image_size": [48, 64]}\' (default: what it records)',
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    with open("/proc/loadavg") as handle:
        load = handle.read().split()[:3]
    print(
        f"torch {torch.__version__}, device {device}, threads {torch.get_num_threads()}, "
        f"batch {args.batch}x3x{args.size}x{args.size}, {args.steps} steps, "
        f"{args.repeats} interleaved repeats, load average {' '.join(load)}"
    )
    results: list[dict[str, Any]] = []
    for label in args.models.split(",") if args.apgd else []:
        name, kwargs = MODELS_TO_RUN[label]
        common = {"batch": args.batch, "size": args.size, "steps": args.steps}
        apgd = bench_apgd(
            label, name, kwargs, **common,
            repeats=args.repeats, eps=args.eps, stop_eps=args.stop_eps, device=device,
        )  # fmt: skip
        _print_apgd(apgd, device)
        results.append(apgd)
    if args.sea:
        sea = bench_sea(
            steps=args.sea_steps,
            batch=args.sea_batch,
            size=args.sea_size,
            eps=args.eps,
            device=device,
        )
        print(
            f"\nsea on segformer-b0, batch {sea['batch']}x3x{sea['size']}x{sea['size']}, "
            f"{sea['steps_per_loss']} iterations per loss: {sea['seconds']:.1f} s"
        )
        results.append({"sea": sea})
    for stop_eps in args.stop_eps_list.split(",") if args.stop_checkpoint else []:
        stop = bench_trained_stop(
            args.stop_checkpoint, steps=args.sea_steps, batch=args.sea_batch,
            eps=float(stop_eps), device=device,
            data_spec=None if args.stop_data is None else json.loads(args.stop_data),
        )  # fmt: skip
        print(
            f"\nsea early stop on {stop['checkpoint']} ({stop['batch']} test images of "
            f"{stop['size'][0]}x{stop['size'][1]}, eps {stop['eps']:g}, "
            f"{stop['steps_per_loss']} per loss): {stop['seconds']['off']:.1f} s off, "
            f"{stop['seconds']['on']:.1f} s on (x{stop['speedup']:.2f}; "
            f"{stop['images_fully_fooled']} of {stop['batch']} images fully fooled)"
        )
        results.append({"sea_early_stop": stop})
    for label in [] if args.skip_pgd else args.models.split(","):
        name, kwargs = MODELS_TO_RUN[label]
        result = bench_model(
            label,
            name,
            kwargs,
            batch=args.batch,
            size=args.size,
            steps=args.steps,
            repeats=args.repeats,
            eps=args.eps,
            device=device,
        )
        results.append(result)
        s = result["s_per_step"]
        print(f"\n{label} ({result['params_m']:.1f} M params), seconds per PGD step (median):")
        for key, value in s.items():
            mem5, mem20 = result["memory_mib_5_vs_20_steps"][key]
            kind = "peak CUDA MiB" if device.type == "cuda" else "peak RSS MiB"
            print(
                f"  {key:<13} {value:.4f} s   {kind} after 5 / 20 steps: {mem5:.0f} / {mem20:.0f}"
            )
        print(f"  robustseg / floor        = {result['robustseg_over_floor']:.3f}")
        if "robustseg_over_torchattacks" in result:
            print(f"  robustseg / torchattacks = {result['robustseg_over_torchattacks']:.3f}")
    with open("/proc/loadavg") as handle:
        print(f"\nload average after: {' '.join(handle.read().split()[:3])}")
    if args.json:
        print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
