"""The hidden-loss study rechecked: its published rows retrained with the code as it is now.

``run DATASET [--seeds K] [--model deeplabv3] [--all-rows]`` retrains the headline rows of
docs/study-hidden.md (the baselines, the centre and the chosen default; with ``--all-rows``
every row published for that model and seed, i.e. the whole seed-0 sweep) with the study's
configs and evaluation, into ``robustseg-runs/study-hidden-recheck/<dataset>-<model>-seed<k>/``,
and prints each of their cells against the published one (the study's own runs untouched).

``report`` collects those runs into docs/study-hidden/recheck.json (merged over the
committed file: a (dataset, model, seed) rerun here replaces the committed one) and writes
the recheck tables of docs/study-hidden.md, published against now, from that file only.

    .venv/bin/python benchmarks/study_hidden_recheck.py run camvid --all-rows
    .venv/bin/python benchmarks/study_hidden_recheck.py run camvid --model deeplabv3
    .venv/bin/python benchmarks/study_hidden_recheck.py report

(``benchmarks/study_hidden.py recheck ...`` is the same ``run``.) Run from the repository root.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import study_hidden as study

ROOT = Path("robustseg-runs/study-hidden-recheck")
RESULTS = study.DOCS / "recheck.json"
#: The headline rows a recheck retrains: the baselines, the centre and the chosen default.
HEADLINE = (*study.BASELINES, "hidden-at", "hidden-at[detach]")
#: The seed spread the seed-0 tables of docs/study-hidden.md tell the reader to assume.
SEED0_SPREAD = 0.007
Cells = dict[tuple[str, float], float]


def _published() -> dict[study.Key, Cells]:
    return study._table_from(json.loads((study.DOCS / "results.json").read_text()))


def rows_to_recheck(dataset: str, model: str, seed: int, *, all_rows: bool) -> list[str]:
    """The published labels of ``dataset`` / ``model`` at ``seed``, in table order: the
    headline ones, or with ``all_rows`` every one."""
    rows = sorted(
        (label for ds, mdl, s, label in _published() if (ds, mdl, s) == (dataset, model, seed)),
        key=study._order,
    )
    rows = [label for label in rows if all_rows or label in HEADLINE]
    if not rows:
        published = study.DOCS / "results.json"
        sys.exit(f"{published} publishes no {model} rows for {dataset} at seed {seed}")
    return rows


def run(dataset: str, seed: int = 0, *, model: str = "segformer", all_rows: bool = False) -> int:
    """Retrain the rows of :func:`rows_to_recheck` with the code as it is now, into their own
    bench directory, and print every cell of theirs (per attack and eps, and the robust
    score) against the published one; returns how many cells differ by more than the
    spread the seed-0 tables claim (:data:`SEED0_SPREAD`)."""
    rows = rows_to_recheck(dataset, model, seed, all_rows=all_rows)
    specs = study._specs_by_label(dataset)
    out = ROOT / f"{dataset}-{model}-seed{seed}"
    overrides: dict[str, Any] = {"seed": seed, "out": str(out)}
    if model != "segformer":
        overrides["models"] = [study.MODELS[model]]
    overrides["defenses"] = [specs[label] for label in rows]
    study._bench(study._stage1_config(dataset).with_overrides(**overrides))
    measured = _run_record(out)
    published = _published()
    print(f"\nrecheck {dataset} {model}, seed {seed}: commit {measured['commit']}, "
          f"{measured['cpu_model']}; published -> measured (difference)")  # fmt: skip
    beyond = total = 0
    for label in rows:
        pairs = _pairs(
            published[(dataset, model, seed, label)], study.cells_from(measured["rows"][label])
        )
        total += len(pairs)
        beyond += sum(not abs(now - before) <= SEED0_SPREAD for _, before, now in pairs)
        shown = [p for p in pairs if p[0].startswith(study.WORST) or p[0] == "robust"]
        print(f"{label}: " + ", ".join(f"{n} {b:.3f}->{m:.3f} ({m - b:+.3f})" for n, b, m in shown))
    print(f"recheck {dataset} {model}: {total - beyond} of {total} cells within {SEED0_SPREAD:g}")
    return beyond


def _pairs(old: Cells, new: Cells) -> list[tuple[str, float, float]]:
    """(cell name, published, now) for every published cell, then the robust score."""
    pairs = [(f"{a} {e:g}", old[(a, e)], new.get((a, e), math.nan)) for a, e in sorted(old)]
    return [*pairs, ("robust", study.robust_score(old), study.robust_score(new))]


def _run_record(run_dir: Path) -> dict[str, Any]:
    """One recheck bench directory as a JSON-able record: where it ran and every cell."""
    data = json.loads((run_dir / "results.json").read_text())
    name, seed = run_dir.name.rsplit("-seed", 1)
    dataset, model = name.split("-", 1)
    rows: dict[str, dict[str, float]] = defaultdict(dict)
    for cell in data["cells"]:
        rows[cell["defense"]][f"{cell['attack']}@{cell['eps']:g}"] = cell["miou"]
    machine = data.get("machine", {})
    return {
        "dataset": dataset,
        "model": model,
        "seed": int(seed),
        "commit": machine.get("commit"),
        "cpu_model": machine.get("cpu_model"),
        "torch_threads": machine.get("torch_threads"),
        "rows": dict(sorted(rows.items())),
    }


def collect(committed: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every recheck run under ROOT merged over ``committed`` (recheck.json as published):
    a (dataset, model, seed) rerun here replaces the committed one, the others stay."""
    runs = {(r["dataset"], r["model"], r["seed"]): r for r in (committed or {}).get("runs", [])}
    for path in sorted(ROOT.glob("*/results.json")):
        record = _run_record(path.parent)
        runs[(record["dataset"], record["model"], record["seed"])] = record
    return {"spread_claimed": SEED0_SPREAD, "runs": [runs[k] for k in sorted(runs)]}


def render_tables(recheck: dict[str, Any], published: dict[str, Any]) -> str:
    """The recheck tables of docs/study-hidden.md: per rechecked (dataset, model, seed),
    clean mIoU and robust score published against now, from the two files only."""
    table = study._table_from(published)
    lines: list[str] = []
    for run in recheck["runs"]:
        key = (run["dataset"], run["model"], run["seed"])
        name = "SegFormer-B0" if run["model"] == "segformer" else "DeepLabV3-ResNet18"
        lines.append(f"\n#### {run['dataset']}, {name}, seed {run['seed']}: published -> now\n")
        lines.append(
            "| defense | clean published | clean now | robust published | robust now | change |"
        )
        lines.append("|---|---:|---:|---:|---:|---:|")
        beyond = total = 0
        largest = 0.0
        for label in sorted(run["rows"], key=study._order):
            old, new = table[(*key, label)], study.cells_from(run["rows"][label])
            pairs = _pairs(old, new)
            total += len(pairs)
            beyond += sum(not abs(b - a) <= recheck["spread_claimed"] for _, a, b in pairs)
            largest = max(largest, *(abs(b - a) for _, a, b in pairs))
            (_, r_old, r_new) = pairs[-1]
            clean = (study.WORST, 0.0)
            lines.append(
                f"| `{label}` | {old[clean]:.3f} | {new[clean]:.3f} | {r_old:.3f} | "
                f"{r_new:.3f} | {r_new - r_old:+.3f} |"
            )
        threads = f"{run['torch_threads']} torch thread" + "s" * (run["torch_threads"] != 1)
        flags = " --all-rows" if len(run["rows"]) > len(HEADLINE) else ""
        flags += "" if run["model"] == "segformer" else f" --model {run['model']}"
        lines.append(
            f"\nMeasured: commit `{run['commit']}`, {run['cpu_model']}, {threads} per run, "
            "`.venv/bin/python benchmarks/study_hidden_recheck.py run "
            f"{run['dataset']}{flags}`, tolerance: one seed, not measured over seeds; "
            f"{total - beyond} of {total} cells within the {recheck['spread_claimed']:g} the "
            f"seed-0 tables claimed (largest change {largest:.3f})."
        )
    return "\n".join(lines).strip() + "\n"


BEGIN, END = (
    "<!-- recheck tables: begin (benchmarks/study_hidden_recheck.py report) -->",
    "<!-- recheck tables: end -->",
)


def report() -> None:
    """Write docs/study-hidden/recheck.json and the recheck tables of docs/study-hidden.md."""
    from _doc_blocks import publish, require_runs  # benchmarks/ is on sys.path as a script

    require_runs(ROOT, "run a recheck first")
    recheck = collect(json.loads(RESULTS.read_text()) if RESULTS.exists() else None)
    tables = render_tables(recheck, json.loads((study.DOCS / "results.json").read_text()))
    publish(recheck, RESULTS, tables, Path("docs/study-hidden.md"), (BEGIN, END))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage", choices=["run", "report"])
    parser.add_argument("dataset", nargs="?", choices=study.DATASETS)
    parser.add_argument("--model", choices=list(study.MODELS), default="segformer")
    parser.add_argument("--all-rows", action="store_true", help="every published row")
    parser.add_argument("--seeds", default="0", help="the seeds to recheck (e.g. 0,1)")
    args = parser.parse_args(argv)
    if args.stage == "report":
        report()
        return
    if args.dataset is None:
        parser.error(f"`run` needs a dataset: {', '.join(study.DATASETS)}")
    for seed in (int(s) for s in args.seeds.split(",")):
        run(args.dataset, seed, model=args.model, all_rows=args.all_rows)


if __name__ == "__main__":
    main()
