"""Load held: a grid of >= 2,000 cells, killed with SIGKILL three times, resumed identical.

1. Writes a bench TOML of cheap cells (tiny SegFormer variants, 32 px synthetic images, 2
   test images, 1 epoch on 4 items; FGSM and 1-step PGD-family attacks at many eps, a few
   corruptions at every severity) into ``ROOT``.
2. Runs ``robustseg bench`` on it uninterrupted into ``ROOT/a``.
3. Runs it into ``ROOT/b``, SIGKILLs the process when the cache holds a seeded random number
   of finished cells (three times, restarting each time), then lets it finish.
4. Compares the two results.json: every field except those that say how long something
   took or where it ran (``seconds``, ``machine``, each cell's and training's ``seconds``,
   ``config.out``), plus every cached per-image confusion matrix (``cache/cells/*.npy``).
5. Times ``robustseg show`` (the summary and ``--all``) and ``robustseg report`` on ``ROOT/b``,
   and prints the size of the output and of each report file.

Every run is a fresh process (``python -m robustseg``, as a user runs it), with one thread.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/load_held.py               # the full grid
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/load_held.py --small       # about 300 cells
    .venv/bin/python benchmarks/load_held.py --root /tmp/lh --seed 3 --json out.json
    .venv/bin/python benchmarks/load_held.py --readability /tmp/lh/b   # step 5 only
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

#: The fields of results.json that say how long something took or where it ran.
TIMING_FIELDS = ("seconds", "machine")
#: The fields of each cell and training record that are timings.
RECORD_TIMINGS = ("seconds",)
REPORT_FILES = ("report.html", "matrix.md", "matrix.csv", "heatmap.png", "curves.png")

_MODELS = (
    ("tiny", {}),
    ("tiny-d16", {"decoder_hidden_size": 16}),
    ("tiny-nodrop", {"drop_path_rate": 0.0, "classifier_dropout_prob": 0.0}),
)
_DEFENSES = """
[[defenses]]
name = "none"

[[defenses]]
name = "at"
args = { attack = { name = "pgd", steps = 1 } }

[[defenses]]
name = "mixed-at"
args = { attack = { name = "pgd", steps = 1 } }
sweep = { clean_weight = [0.3, 0.7] }

[[defenses]]
name = "hidden-at"
args = { attack = { name = "pgd", steps = 1 } }
sweep = { lam = [0.1, 1.0] }
"""
_ATTACKS = """
[[attacks]]
name = "fgsm"

[[attacks]]
name = "pgd"
args = { steps = 1 }

[[attacks]]
name = "bim"
args = { steps = 1 }

[[attacks]]
name = "segpgd"
args = { steps = 1 }

[[attacks]]
name = "cospgd"
args = { steps = 1 }

[[attacks]]
name = "apgd"
args = { steps = 1 }
"""


def bench_toml(small: bool) -> str:
    """The grid: 3 models x 6 defenses x (6 L-p attacks x 12 eps + 4 corruptions x 5
    severities + their summary rows); ``small``: 1 model, 3 eps, 2 corruptions."""
    eps = [0.0, 0.002, 0.004, 0.008] if small else [0.0] + [0.002 * k for k in range(1, 13)]
    corruptions = ["gaussian_noise", "fog"]
    if not small:
        corruptions += ["brightness", "contrast"]
    lines = [
        'dataset = "synthetic-indoor"',
        "image_size = 32",
        "max_train_items = 4",
        "max_test_items = 2",
        "val_fraction = 0.0",
        'val_split = ""',
        "epochs = 1",
        f"eps = [{', '.join(f'{e:g}' for e in eps)}]",
        "eval_batch_size = 2",
        'device = "cpu"',
        "seed = 0",
        f"corruptions = {json.dumps(corruptions)}",
        "severities = [1, 2, 3, 4, 5]",
        "",
        "[train]",
        "batch_size = 4",
    ]
    for label, config in _MODELS[:1] if small else _MODELS:
        extra = f", config = {_inline(config)}" if config else ""
        lines += ["", "[[models]]", 'name = "segformer"', f'label = "{label}"']
        lines += [f'args = {{ variant = "tiny"{extra} }}']
    return "\n".join(lines) + "\n" + _DEFENSES + _ATTACKS


def _inline(table: dict[str, Any]) -> str:
    return "{ " + ", ".join(f"{k} = {json.dumps(v)}" for k, v in table.items()) + " }"


def say(text: str) -> None:
    """Print a line at once (the log follows the run)."""
    print(text, flush=True)


def _env() -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    return env


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "robustseg", *args]


def run_cli(*args: str) -> tuple[float, str]:
    """Run ``robustseg ARGS`` to completion; ``(seconds, stdout)``. Raises on failure."""
    started = time.perf_counter()
    proc = subprocess.run(_cli(*args), env=_env(), capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(f"robustseg {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return seconds, proc.stdout


def cached_cells(out: Path) -> int:
    """How many cells the cache of ``out`` holds (a cell's .json is written last)."""
    return sum(1 for _ in (out / "cache" / "cells").glob("*.json"))


def _kill_at(args: list[str], out: Path, threshold: int) -> tuple[float, int]:
    """Start the bench, SIGKILL it once the cache holds ``threshold`` cells; ``(seconds,
    cells cached after the kill)``."""
    started = time.perf_counter()
    proc = subprocess.Popen(
        args, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    while proc.poll() is None and cached_cells(out) < threshold:
        time.sleep(0.02)
    if proc.poll() is not None:
        raise SystemExit(f"the bench ended before {threshold} cells: {proc.stderr.read()}")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return time.perf_counter() - started, cached_cells(out)


def interrupted_run(
    config: Path, out: Path, total: int, kills: int, seed: int
) -> tuple[float, list[dict[str, Any]]]:
    """The bench into ``out``, killed ``kills`` times at seeded random cell counts in
    [5 %, 95 %] of ``total``, resumed each time, then finished; ``(seconds, kills)``."""
    rng = random.Random(seed)
    thresholds = sorted(rng.sample(range(max(1, total // 20), total * 19 // 20), kills))
    args = _cli("bench", str(config), "--out", str(out), "--no-progress")
    seconds, log = 0.0, []
    for threshold in thresholds:
        spent, done = _kill_at(args, out, threshold)
        seconds += spent
        log.append({"threshold": threshold, "cells_done": done, "after_s": round(spent, 2)})
        say(f"  kill {len(log)}: SIGKILL at {done} of {total} cached cells, {spent:.1f} s in")
    spent, _ = run_cli("bench", str(config), "--out", str(out), "--no-progress")
    return seconds + spent, log


def _strip(document: dict[str, Any]) -> dict[str, Any]:
    """results.json without its timings, machine and output path."""
    doc = {k: v for k, v in document.items() if k not in TIMING_FIELDS}
    doc["config"] = {k: v for k, v in doc["config"].items() if k != "out"}
    for key in ("cells", "trainings"):
        doc[key] = [{k: v for k, v in r.items() if k not in RECORD_TIMINGS} for r in doc[key]]
    return doc


def differing_fields(a: Any, b: Any, path: str = "") -> set[str]:
    """The paths (list indices as ``[]``) where two JSON documents differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        found: set[str] = set()
        for key in sorted(set(a) | set(b)):
            found |= differing_fields(a.get(key), b.get(key), f"{path}.{key}")
        return found
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return set().union(
            *(differing_fields(x, y, f"{path}[]") for x, y in zip(a, b, strict=True))
        )
    return set() if a == b else {path or "."}


def compare(out_a: Path, out_b: Path) -> dict[str, Any]:
    """What differs between the two runs: all fields, the stripped ones, the matrices."""
    a = json.loads((out_a / "results.json").read_text())
    b = json.loads((out_b / "results.json").read_text())
    npy_a = sorted(p.name for p in (out_a / "cache" / "cells").glob("*.npy"))
    npy_b = sorted(p.name for p in (out_b / "cache" / "cells").glob("*.npy"))
    cells = out_a / "cache" / "cells", out_b / "cache" / "cells"
    same_matrices = npy_a == npy_b and all(
        np.array_equal(np.load(cells[0] / n), np.load(cells[1] / n)) for n in npy_a
    )
    fields = ("model", "defense", "attack", "family", "column", "miou")
    return {
        "cells": len(a["cells"]),
        "complete": a["complete"] and b["complete"],
        "differing_fields": sorted(differing_fields(a, b)),
        "identical_without_timings": _strip(a) == _strip(b),
        "same_mious": [[c[f] for f in fields] for c in a["cells"]]
        == [[c[f] for f in fields] for c in b["cells"]],
        "confusion_matrices": len(npy_a),
        "same_confusion_matrices": same_matrices,
    }


def readability(out: Path) -> dict[str, Any]:
    """Time ``robustseg show`` (summary, ``--all``) and ``robustseg report`` on ``out``."""
    found: dict[str, Any] = {}
    for name, extra in (("show", ()), ("show --all", ("--all",))):
        seconds, text = run_cli("show", str(out), *extra)
        found[name] = {"s": round(seconds, 2), "lines": text.count("\n"), "chars": len(text)}
    seconds, _ = run_cli("report", str(out))
    found["report"] = {"s": round(seconds, 2)}
    found["files"] = {n: (out / n).stat().st_size for n in REPORT_FILES if (out / n).exists()}
    startup, _ = run_cli("--version")
    found["startup_s"] = round(startup, 2)
    return found


def main() -> None:
    """Run the whole benchmark and print its numbers."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("robustseg-runs/load-held"))
    parser.add_argument("--small", action="store_true", help="a grid of about 300 cells")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill moments")
    parser.add_argument("--kills", type=int, default=3)
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    parser.add_argument(
        "--readability", type=Path, metavar="OUT", help="only time show and report on OUT"
    )
    args = parser.parse_args()
    if args.readability is not None:
        say(json.dumps(readability(args.readability), indent=2))
        return
    root = args.root
    if root.exists() and any(root.iterdir()):
        raise SystemExit(f"--root {root} is not empty: give a new directory")
    root.mkdir(parents=True, exist_ok=True)
    config = root / "bench.toml"
    config.write_text(bench_toml(args.small))
    out_a, out_b = root / "a", root / "b"
    say(f"config {config}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    wall_a, _ = run_cli("bench", str(config), "--out", str(out_a), "--no-progress")
    total = cached_cells(out_a)
    say(f"A (uninterrupted): {wall_a:.1f} s, {total} cached cells")
    wall_b, kills = interrupted_run(config, out_b, total, args.kills, args.seed)
    say(f"B ({len(kills)} kills, resumed): {wall_b:.1f} s")
    numbers = {"wall_a_s": round(wall_a, 1), "wall_b_s": round(wall_b, 1), "kills": kills}
    numbers |= compare(out_a, out_b)
    say(json.dumps(numbers, indent=2))
    numbers["readability"] = readability(out_b)
    say(json.dumps(numbers["readability"], indent=2))
    identical = numbers["identical_without_timings"] and numbers["same_confusion_matrices"]
    say(f"cells {numbers['cells']}, identical: {'yes' if identical else 'no'}")
    if args.json:
        args.json.write_text(json.dumps(numbers, indent=2) + "\n")


if __name__ == "__main__":
    main()
