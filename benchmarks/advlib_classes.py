"""Which ``advlib:*`` entries work on a model's class count, measured (docs/concepts.md,
"Which entries work on 2 classes (measured)").

For every checkpoint (its test split: the dataset it was trained on, rebuilt by
``checkpoint_data``, or ``--dataset``), every entry of
``robustseg.attacks.advlib_adapter.ENTRIES``, every norm the entry runs in and both modes
(untargeted unless the entry is targeted only; targeted with ``obstacle-to-free``), and
every eps of the norm: the clean mIoU, the mIoU under the projected attack, the drop with
its paired standard error over the images, the largest distance of an attacked image from
its clean one (it must stay in the eps ball) and a verdict:

- ``works``: the drop is above ``--min-drop`` and above 3 standard errors;
- ``raises mIoU``: the mIoU rises by as much;
- ``fools nothing``: neither;
- ``error: ...``: the attack raised (ALMA prox's top-3 logits on 2 classes).

The adapter's class-count refusal is lifted for the measurement (the ``refused`` column
says whether the adapter refuses the run); ``pgd`` in the same norm is the reference that
the model is attackable at that eps.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/advlib_classes.py \\
        --checkpoint runs/indoor2/best.safetensors --checkpoint runs/camvid11/best.safetensors \\
        --n 16 --eps-linf 0.01 0.03 --eps-l2 0.5 1.0 --steps 100
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from robustseg.attacks import create_attack
from robustseg.attacks.advlib_adapter import ENTRIES, AdvLibAttack
from robustseg.datasets.checkpoint_data import checkpoint_data
from robustseg.engine import EvalResult, evaluate, load_model
from robustseg.errors import ConfigError

TARGET = "obstacle-to-free"
TOL = 1e-5
#: The reference attack's steps.
PGD_STEPS = 20


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", action="append", required=True, type=Path)
    parser.add_argument("--dataset", help="DATASETS name (default: the checkpoint's)")
    parser.add_argument("--split", default="test")
    parser.add_argument("--n", type=int, default=16, help="test images per checkpoint")
    parser.add_argument("--eps-linf", type=float, nargs="+", default=[0.01, 0.03])
    parser.add_argument("--eps-l2", type=float, nargs="+", default=[0.5, 1.0])
    parser.add_argument("--steps", type=int, default=100, help="adv-lib steps per run")
    parser.add_argument("--entries", nargs="+", default=list(ENTRIES))
    parser.add_argument("--modes", nargs="+", default=["untargeted", "targeted"])
    parser.add_argument("--min-drop", type=float, default=0.02)
    return parser.parse_args(argv)


def runs(entries: list[str], modes: list[str]) -> Iterator[tuple[str, str, bool]]:
    """``(entry, norm, targeted)`` for every entry, norm and mode it runs in."""
    for name in entries:
        entry = ENTRIES[name]
        for norm in entry.norms:
            for targeted in (False, True):
                if (targeted or not entry.targeted_only) and (
                    ("targeted" if targeted else "untargeted") in modes
                ):
                    yield name, norm, targeted


def make_attack(name: str, norm: str, eps: float, targeted: bool, steps: int, data: Any) -> Any:
    """The attack, created as the bench creates it; an adv-lib entry without its refusal."""
    args: dict[str, Any] = {"norm": norm, "steps": steps}
    if targeted:
        args["target"] = TARGET
    attack = create_attack({"name": name, **args}, eps=eps, data=data)
    if isinstance(attack, AdvLibAttack):  # measure what the refusal would hide
        attack.entry = dataclasses.replace(
            attack.entry, min_classes=1, min_classes_targeted=1, norm_min_classes=()
        )
    return attack


def refused(name: str, norm: str, targeted: bool, num_classes: int) -> bool:
    """Whether the adapter refuses the run on a model with ``num_classes`` classes."""
    return num_classes < ENTRIES[name].needed_classes(norm, targeted)


def distance(result: EvalResult, clean: EvalResult, norm: str) -> float:
    """The largest distance of an attacked image from its clean one."""
    assert result.inputs is not None and clean.inputs is not None
    delta = (result.inputs - clean.inputs).flatten(1)
    per_image = delta.abs().amax(1) if norm == "linf" else delta.norm(p=2, dim=1)
    return float(per_image.max())


def verdict(drop: float, se: float, min_drop: float) -> str:
    """``works`` / ``raises mIoU`` / ``fools nothing`` (see the module docstring)."""
    if drop > max(min_drop, 3 * se):
        return "works"
    if -drop > max(min_drop, 3 * se):
        return "raises mIoU"
    return "fools nothing"


def measure(model: Any, data: Any, clean: EvalResult, spec: dict[str, Any]) -> dict[str, Any]:
    """One row: the attacked mIoU of ``spec`` (name, norm, eps, targeted, steps, min_drop, n)."""
    row = {**spec, "clean": clean.miou}
    attack = make_attack(spec["name"], spec["norm"], spec["eps"], spec["targeted"],
                         spec["steps"], data)  # fmt: skip
    start = time.perf_counter()
    try:
        result = evaluate(model, data, attack=attack, batch_size=spec["n"], device="cpu",
                          keep_inputs=True, limit=spec["n"])  # fmt: skip
    except (RuntimeError, ValueError, IndexError) as exc:
        return {**row, "verdict": f"error: {str(exc).splitlines()[0][:60]}"}
    diffs = [c - a for c, a in zip(clean.per_image_miou, result.per_image_miou, strict=True)]
    drop = clean.miou - result.miou
    se = statistics.stdev(diffs) / math.sqrt(len(diffs)) if len(diffs) > 1 else 0.0
    dist = distance(result, clean, spec["norm"])
    check = "" if dist <= spec["eps"] + TOL else " (outside the ball!)"
    return {
        **row,
        "attacked": result.miou,
        "drop": drop,
        "se": se,
        "dist": dist,
        "obstacle_as_free": result.obstacle_as_free,
        "verdict": verdict(drop, se, spec["min_drop"]) + check,
        "seconds": time.perf_counter() - start,
    }


def setting(path: Path, args: argparse.Namespace) -> tuple[Any, Any, str]:
    """The model, its test split and a title."""
    model, meta = load_model(path)
    data = checkpoint_data(meta, split=args.split, dataset=args.dataset).dataset
    title = f"{path} ({data.num_classes} classes, {min(args.n, len(data))} {args.split} images)"
    return model.eval(), data, title


FORMAT = "| {classes} | {entry} | {norm} | {mode} | {eps:g} | {clean} | {attacked} | {drop} | {dist} | {refused} | {verdict} |"  # noqa: E501


def print_row(row: dict[str, Any], classes: int) -> None:
    """One markdown table row."""

    def num(key: str, fmt: str = ".3f") -> str:
        return format(row[key], fmt) if key in row and row[key] is not None else "-"

    drop = f"{num('drop', '+.3f')} ± {num('se')}" if "drop" in row else "-"
    mode = "targeted" if row["targeted"] else "untargeted"
    is_refused = row["name"] in ENTRIES and refused(
        row["name"], row["norm"], row["targeted"], classes
    )
    print(FORMAT.format(classes=classes, entry=row["name"], norm=row["norm"], mode=mode,
                        eps=row["eps"], clean=num("clean"), attacked=num("attacked"), drop=drop,
                        dist=num("dist", ".4g"), refused="yes" if is_refused else "no",
                        verdict=row["verdict"]), flush=True)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Measure every checkpoint; print one table per checkpoint."""
    args = parse_args(argv)
    torch.set_num_threads(1)
    for path in args.checkpoint:
        model, data, title = setting(path, args)
        clean = evaluate(model, data, batch_size=args.n, device="cpu", keep_inputs=True,
                         limit=args.n)  # fmt: skip
        print(f"\n{title}: clean mIoU {clean.miou:.3f}, pixel accuracy "
              f"{clean.pixel_accuracy:.3f}\n")  # fmt: skip
        print("| classes | entry | norm | mode | eps | clean | attacked | drop ± se | max dist"
              " | refused | verdict |\n|---|---|---|---|---|---|---|---|---|---|---|")  # fmt: skip
        planned = [*runs(args.entries, args.modes), ("pgd", "linf", False), ("pgd", "l2", False)]
        for name, norm, targeted in planned:
            for eps in args.eps_linf if norm == "linf" else args.eps_l2:
                steps = PGD_STEPS if name == "pgd" else args.steps
                spec = {"name": name, "norm": norm, "eps": eps, "targeted": targeted,
                        "steps": steps, "min_drop": args.min_drop, "n": args.n}  # fmt: skip
                try:
                    row = measure(model, data, clean, spec)
                except ConfigError as exc:
                    row = {**spec, "verdict": f"refused: {exc.message}"}
                print_row(row, data.num_classes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
