"""The hidden-loss question re-asked under SEA (docs/study-hidden.md, "Under SEA").

The final comparison of the hidden-loss study (``none``, ``at``, ``mixed-at`` and the chosen
``hidden-at``, the library default) is trained again and attacked at eps 0.005, 0.01 and
0.02 by PGD-10 (the paper's kind of evaluation, the bench default) and by ``sea`` (the SEA
ensemble: APGD with balanced-masked-CE, masked-CE and JS over the 2 / 1.5 / 1 eps
schedule); the bench's ``worst-case`` row is per image the worst of the two. Settings:

- ``camvid-segformer``, ``synthetic-segformer``: the study's from-scratch protocol
  (benchmarks/study_hidden/*.toml), seeds 0, 1, 2; ``camvid-deeplabv3`` (ResNet18, the first
  24 test images): the same on CamVid, seeds 0, 1;
- ``finetune``: benchmarks/camvid_finetune.toml (SegFormer-B0 fine-tuned from the CamVid
  pretrained model, binary free space: the setting where the undefended model loses more
  than 10 mIoU points at eps 0.01 under PGD), seed 0;
- ``multiclass``: the same fine-tuning on CamVid's 11 classes, seed 0.

    .venv/bin/python benchmarks/study_hidden_sea.py run camvid-segformer synthetic-segformer
    .venv/bin/python benchmarks/study_hidden_sea.py budget finetune --defenses none,at
    .venv/bin/python benchmarks/study_hidden_sea.py report

``budget`` attacks the seed-0 models of a setting with ``sea`` at 100 iterations per loss
at eps 0.01: how much the reduced budget of the grid leaves on the table.

``report`` merges what was run here into the published docs/study-hidden/sea.json: each
(setting, seed) run here replaces the published one, the others stay, and every table
says under it at which commit and on which processor each of its seeds was measured.

Run from the repository root, after benchmarks/pretrain.py (the fine-tuning settings start
from its model). Outputs: ``robustseg-runs/study-hidden-sea/<setting>-seed<k>/`` (bench
directories), ``docs/study-hidden/sea.json`` and the tables in docs/study-hidden.md.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any

ROOT = Path("robustseg-runs/study-hidden-sea")
BENCHMARKS = Path(__file__).parent
DOCS = Path("docs/study-hidden")
ROBUST_EPS = (0.005, 0.01, 0.02)
DEFENSES = ("none", "at", "mixed-at", "hidden-at")
PGD, SEA, WORST = "pgd", "sea", "worst-case"
#: Iterations of each of SEA's three APGD runs (its default is 300: see the doc for why).
SEA_STEPS = 20
#: setting -> (base config, overrides, seeds)
SETTINGS: dict[str, tuple[str, dict[str, Any], tuple[int, ...]]] = {
    "camvid-segformer": ("study_hidden/camvid.toml", {}, (0, 1, 2)),
    "synthetic-segformer": ("study_hidden/synthetic.toml", {}, (0, 1, 2)),
    "camvid-deeplabv3": (
        "study_hidden/camvid.toml",
        {
            "models": [{"name": "deeplabv3", "args": {"encoder_name": "resnet18"}}],
            "max_test_items": 24,
        },
        (0, 1),  # two seeds: DeepLabV3 is ~3x SegFormer-B0's cost on a CPU
    ),
    "finetune": ("camvid_finetune.toml", {"max_test_items": 32}, (0,)),
    "multiclass": (
        "camvid_finetune.toml",
        {"max_test_items": 32, "dataset_args": {"mode": "multiclass"}},
        (0,),
    ),
}
TITLES = {
    "camvid-segformer": "CamVid binary, SegFormer-B0 from scratch (48x64)",
    "synthetic-segformer": "synthetic-indoor, SegFormer-B0 from scratch (48x48)",
    "camvid-deeplabv3": "CamVid binary, DeepLabV3-ResNet18 from scratch (48x64)",
    "finetune": "CamVid binary, SegFormer-B0 fine-tuned from the CamVid model (96x128)",
    "multiclass": "CamVid 11 classes, SegFormer-B0 fine-tuned from the CamVid model (96x128)",
}


def _run_dir(setting: str, seed: int) -> Path:
    return ROOT / f"{setting}-seed{seed}"


def config_for(setting: str, seed: int) -> Any:
    """The bench config of one setting and seed."""
    from robustseg.bench.config_file import load_config

    base, overrides, _ = SETTINGS[setting]
    return load_config(BENCHMARKS / base).with_overrides(
        **overrides,
        seed=seed,
        out=str(_run_dir(setting, seed)),
        eps=[0.0, *ROBUST_EPS],
        defenses=[{"name": name} for name in DEFENSES],
        attacks=[
            {"name": PGD, "args": {"steps": 10}},
            {"name": SEA, "args": {"steps": SEA_STEPS}},
        ],
    )


def run(settings: list[str], seeds: tuple[int, ...] | None) -> None:
    """Train and attack every (setting, seed); the bench cache skips what is done."""
    from robustseg.bench import run_bench
    from robustseg.report import publish_report

    for setting in settings:
        for seed in SETTINGS[setting][2]:
            if seeds is not None and seed not in seeds:
                continue
            config = config_for(setting, seed)
            print(f"== {config.out}", flush=True)
            publish_report(run_bench(config, overwrite=True, progress=False), config.out)


#: The budget check: ``sea`` at more iterations per loss on a few models at eps 0.01.
BUDGET_STEPS = 100
BUDGET_EPS = 0.01
BUDGET_FILE = ROOT / "budget.json"


def budget(setting: str, defenses: list[str]) -> None:
    """``sea`` at :data:`BUDGET_STEPS` iterations per loss (vs :data:`SEA_STEPS`) on the
    seed-0 models of ``setting`` at eps 0.01: how much the reduced budget leaves."""
    from robustseg import ATTACKS
    from robustseg._atomic import atomic_write_json
    from robustseg.bench.splits import build_split
    from robustseg.engine import evaluate, load_model

    config = config_for(setting, 0)
    run_dir = _run_dir(setting, 0)
    data = json.loads((run_dir / "results.json").read_text())
    test = build_split(config, config.test_split, train=False)
    done = json.loads(BUDGET_FILE.read_text()) if BUDGET_FILE.exists() else {}
    for record in data["trainings"]:
        key = f"{setting}/{record['defense']}"
        if record["defense"] not in defenses or key in done:
            continue
        model, _ = load_model(run_dir / record["checkpoint"])
        attack = ATTACKS.create(
            SEA, eps=BUDGET_EPS, steps=BUDGET_STEPS, seed=config.seed,
            ignore_index=test.ignore_index,
        )  # fmt: skip
        result = evaluate(model, test, attack=attack, batch_size=config.eval_batch_size)
        done[key] = {
            "steps": BUDGET_STEPS,
            "eps": BUDGET_EPS,
            "miou": result.miou,
            "commit": data.get("machine", {}).get("commit"),  # of the models attacked
        }
        print(f"== {key}: sea x{BUDGET_STEPS} at {BUDGET_EPS:g}: {result.miou:.3f}", flush=True)
        atomic_write_json(BUDGET_FILE, done)


def _sea_weaker(run_dir: Path, cells: list[dict[str, Any]]) -> tuple[int, int, float]:
    """``(images x cells where sea's per-image mIoU is above PGD's, images x cells, the
    largest excess)`` over the attacked eps of one run, from the cached matrices."""
    import numpy as np
    import torch

    from robustseg.metrics import per_image_miou

    by_key = {(c["defense"], c["attack"], c["eps"]): c for c in cells}
    weaker = total = 0
    excess = 0.0
    for (defense, attack, eps), cell in by_key.items():
        pgd = by_key.get((defense, PGD, eps))
        if attack != SEA or eps == 0 or pgd is None:
            continue
        pair = [
            per_image_miou(torch.from_numpy(np.load(run_dir / "cache" / "cells" / f"{c}.npy")))
            for c in (cell["cell_hash"], pgd["cell_hash"])
        ]
        diff = (pair[0] - pair[1])[~(pair[0].isnan() | pair[1].isnan())]
        total += len(diff)
        weaker += int((diff > 1e-9).sum())
        excess = max(excess, float(diff.max()) if len(diff) else 0.0)
    return weaker, total, excess


# ---------------------------------------------------------------------------- results
def _measure_run(run_dir: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """One bench directory's source record (setting, seed, machine, compute seconds, how
    often ``sea`` was weaker than PGD per image) and its per-defense runs."""
    data = json.loads((run_dir / "results.json").read_text())
    setting = run_dir.name.rsplit("-seed", 1)[0]
    seed = data["config"]["seed"]
    weaker, images, excess = _sea_weaker(run_dir, data["cells"])
    machine = data.get("machine", {})
    source = {
        "setting": setting,
        "seed": seed,
        "commit": machine.get("commit"),
        "cpu_model": machine.get("cpu_model"),
        "seconds": sum(t["seconds"] for t in data["trainings"])
        + sum(c["seconds"] for c in data["cells"]),
        "sea_weaker": {"images": images, "weaker": weaker, "max_excess": excess},
    }
    by_defense: dict[str, dict[str, float]] = {}
    for cell in data["cells"]:
        by_defense.setdefault(cell["defense"], {})[f"{cell['attack']}@{cell['eps']:g}"] = cell[
            "miou"
        ]
    runs = [
        {"setting": setting, "seed": seed, "defense": defense, "miou": miou}
        for defense, miou in sorted(by_defense.items())
    ]
    return source, runs


def _committed_sources(committed: dict[str, Any]) -> list[dict[str, Any]]:
    """The source records of a committed sea.json; one written before they were recorded
    gives one per (setting, seed) with its commit, timings and counts unknown (None)."""
    if "sources" in committed:
        return list(committed["sources"])
    keys = sorted({(r["setting"], r["seed"]) for r in committed["runs"]})
    unknown = {"commit": None, "cpu_model": None, "seconds": None, "sea_weaker": None}
    return [{"setting": setting, "seed": seed, **unknown} for setting, seed in keys]


def collect(committed: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every cell of every run under ROOT, merged over ``committed`` (the published
    docs/study-hidden/sea.json): a (setting, seed) measured here replaces the committed
    one, the others are kept, so that a partial rerun updates only what it reran."""
    committed = committed or {"runs": []}
    sources = {(s["setting"], s["seed"]): s for s in _committed_sources(committed)}
    runs = {(r["setting"], r["seed"], r["defense"]): r for r in committed["runs"]}
    for path in sorted(ROOT.glob("*/results.json")):
        source, measured = _measure_run(path.parent)
        key = (source["setting"], source["seed"])
        sources[key] = source
        runs = {k: r for k, r in runs.items() if k[:2] != key}
        runs.update({(*key, r["defense"]): r for r in measured})
    budget = {**committed.get("budget", {}), **_local_budget()}
    # A budget check belongs to the seed-0 models it attacked: dropped once they are retrained.
    budget = {
        key: check
        for key, check in budget.items()
        if (source := sources.get((key.split("/", 1)[0], 0))) is not None
        and check.get("commit") == source["commit"]
    }
    ordered = [sources[k] for k in sorted(sources)]
    return {
        "compute_seconds": sum(s["seconds"] or 0.0 for s in ordered),
        "robust_eps": list(ROBUST_EPS),
        "sea_steps": SEA_STEPS,
        "sources": ordered,
        "runs": [runs[k] for k in sorted(runs)],
        "sea_weaker_than_pgd": _weaker_by_setting(ordered, committed),
        "budget": budget,
    }


def _local_budget() -> dict[str, Any]:
    return json.loads(BUDGET_FILE.read_text()) if BUDGET_FILE.exists() else {}


def _weaker_by_setting(
    sources: list[dict[str, Any]], committed: dict[str, Any]
) -> dict[str, dict[str, Any]]:
    """Per setting, the sea-weaker-than-PGD counts summed over its sources; a setting whose
    sources all predate per-source counts keeps the committed file's total."""
    totals: dict[str, dict[str, Any]] = {}
    for setting in sorted({s["setting"] for s in sources}):
        mine = [s["sea_weaker"] for s in sources if s["setting"] == setting]
        if not any(mine):
            legacy = committed.get("sea_weaker_than_pgd", {}).get(setting)
            if legacy is not None:
                totals[setting] = legacy
            continue
        known = [c for c in mine if c]
        totals[setting] = {
            "images": sum(c["images"] for c in known),
            "weaker": sum(c["weaker"] for c in known),
            "max_excess": max(c["max_excess"] for c in known),
            "runs_counted": len(known),
            "runs": len(mine),
        }
    return totals


def _mean_sd(values: list[float]) -> tuple[float, float]:
    sd = statistics.stdev(values) if len(values) > 1 else math.nan
    return statistics.fmean(values), sd


def _fmt(values: list[float]) -> str:
    mean, sd = _mean_sd(values)
    return f"{mean:.3f}" if math.isnan(sd) else f"{mean:.3f} ± {sd:.3f}"


def _score(miou: dict[str, float], attack: str) -> float:
    """mIoU under ``attack`` averaged over ROBUST_EPS (the robust score)."""
    return statistics.fmean(miou[f"{attack}@{eps:g}"] for eps in ROBUST_EPS)


def render_tables(summary: dict[str, Any]) -> str:
    """The Markdown tables of the "Under SEA" section, from :func:`collect`'s dict only."""
    lines: list[str] = []
    for setting, title in TITLES.items():
        runs = [r for r in summary["runs"] if r["setting"] == setting]
        if not runs:
            continue
        seeds = sorted({r["seed"] for r in runs})
        lines.append(f"\n#### {title}, {len(seeds)} seed{'s' * (len(seeds) > 1)}\n")
        header = ["defense", "clean"]
        for eps in ROBUST_EPS:
            header += [f"PGD {eps:g}", f"SEA {eps:g}", f"worst {eps:g}"]
        header += ["robust PGD", "robust (worst)", "PGD - worst"]
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|---|" + "---:|" * (len(header) - 1))
        for defense in DEFENSES:
            mine = [r["miou"] for r in runs if r["defense"] == defense]
            if not mine:
                continue
            row = [f"`{defense}`", _fmt([m[f"{PGD}@0"] for m in mine])]
            for eps in ROBUST_EPS:
                row += [_fmt([m[f"{a}@{eps:g}"] for m in mine]) for a in (PGD, SEA, WORST)]
            pgd = [_score(m, PGD) for m in mine]
            worst = [_score(m, WORST) for m in mine]
            gap = [p - w for p, w in zip(pgd, worst, strict=True)]
            row += [_fmt(pgd), f"**{_fmt(worst)}**", _fmt(gap)]
            lines.append("| " + " | ".join(row) + " |")
        lines += _footer(summary, setting)
    lines += _budget_table(summary)
    minutes = summary["compute_seconds"] / 60
    untimed = sum(s["seconds"] is None for s in summary.get("sources", []))
    runs = "run" if untimed == 1 else "runs"
    note = f" ({untimed} {runs} of the earlier results file not timed)" if untimed else ""
    lines.append(
        f"\nSEA ran {summary['sea_steps']} iterations per loss. Total measured compute "
        f"(training + evaluation): {minutes:.0f} min{note}."
    )
    return "\n".join(lines).strip() + "\n"


def _footer(summary: dict[str, Any], setting: str) -> list[str]:
    """Under a setting's table: where its runs were measured, and how often ``sea`` was
    weaker than PGD-10 per image."""
    lines = []
    sources = [s for s in summary.get("sources", []) if s["setting"] == setting]
    if sources:
        where = "; ".join(
            f"seed {s['seed']} at `{s['commit']}` ({s['cpu_model'] or 'processor not recorded'})"
            if s["commit"]
            else f"seed {s['seed']} from the earlier results file (commit not recorded)"
            for s in sources
        )
        lines.append(f"\nRuns: {where}.")
    share = summary["sea_weaker_than_pgd"].get(setting)
    if share and share["images"]:
        counted, runs = share.get("runs_counted", 0), share.get("runs", 0)
        over = f" (over the {counted} of {runs} runs that recorded it)" if counted < runs else ""
        lines.append(
            f"\nPer image, `sea` ({summary['sea_steps']} per loss) left a higher mIoU than "
            f"PGD-10 on {share['weaker']} of {share['images']} (image, defense, eps) pairs "
            f"({share['weaker'] / share['images']:.0%}; by at most {share['max_excess']:.3f})"
            f"{over}: "
            "the worst case of both is the robust number."
        )
    return lines


def _budget_table(summary: dict[str, Any]) -> list[str]:
    """SEA at the study's budget against more iterations per loss (seed 0, eps 0.01)."""
    checks = summary.get("budget") or {}
    if not checks:
        return []
    steps = next(iter(checks.values()))["steps"]
    title = f"`sea` at {summary['sea_steps']} and {steps} iterations per loss"
    lines = [f"\n#### The budget: {title}, seed 0\n"]
    lines += [f"| setting / defense | PGD-10 | sea x{summary['sea_steps']} | sea x{steps} |"]
    lines += ["|---|---:|---:|---:|"]
    for key, check in checks.items():
        setting, defense = key.split("/", 1)
        run = next(
            r["miou"]
            for r in summary["runs"]
            if r["setting"] == setting and r["seed"] == 0 and r["defense"] == defense
        )
        eps = f"{check['eps']:g}"
        lines.append(
            f"| {setting} / `{defense}` | {run[f'{PGD}@{eps}']:.3f} | {run[f'{SEA}@{eps}']:.3f} "
            f"| {check['miou']:.3f} |"
        )
    return lines


BEGIN, END = (
    "<!-- sea tables: begin (benchmarks/study_hidden_sea.py report) -->",
    "<!-- sea tables: end -->",
)


def report() -> None:
    """Write docs/study-hidden/sea.json and the tables into docs/study-hidden.md."""
    from _doc_blocks import publish, require_runs  # benchmarks/ is on sys.path as a script

    require_runs(ROOT, "run the study first")
    published = DOCS / "sea.json"
    summary = collect(json.loads(published.read_text()) if published.exists() else None)
    publish(summary, published, render_tables(summary), Path("docs/study-hidden.md"), (BEGIN, END))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage", choices=["run", "budget", "report"])
    parser.add_argument("--defenses", default="none,at", help="budget: the defenses checked")
    parser.add_argument("settings", nargs="*", help=f"run: any of {', '.join(SETTINGS)}")
    parser.add_argument("--seeds", default=None, help="run: only these seeds (e.g. 0,1)")
    args = parser.parse_args()
    if args.stage == "report":
        report()
        return
    if args.stage == "budget":
        for setting in args.settings:
            budget(setting, args.defenses.split(","))
        return
    unknown = [s for s in args.settings if s not in SETTINGS]
    if unknown or not args.settings:
        sys.exit(f"run: name settings among {', '.join(SETTINGS)} (got {args.settings})")
    chosen = None if args.seeds is None else tuple(int(s) for s in args.seeds.split(","))
    run(args.settings, chosen)


if __name__ == "__main__":
    main()
