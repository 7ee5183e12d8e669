"""The hidden-loss study (docs/study-hidden.md): when does ``hidden-at`` help?

Stages, each a real bench run whose cache makes every training happen once:

1. ``sweep DATASET``: the stage-1 config ``benchmarks/study_hidden/DATASET.toml`` (seed 0:
   ``none``, ``at``, ``mixed-at``, the centre ``hidden-at`` setting and one factor changed at a
   time: tapped layers, distance, lambda, base objective, detached clean branch) plus, on
   synthetic-indoor (the cheaper, more vulnerable setting), lambda in {0.1, 1, 10} for every
   other distance (distances differ in scale, so lambda means something else for each).
2. ``seeds DATASET``: seeds 1 and 2 of the baselines and of the best three ``hidden-at``
   settings of stage 1 (ranked by the robust score: worst-case mIoU averaged over eps
   0.005, 0.01, 0.02).
3. ``deeplab``: DeepLabV3-ResNet18 on CamVid, seeds 0-2, baselines and the best setting
   (best mean robust score over the three SegFormer seeds).
4. ``report``: docs/study-hidden/results.json (every cell of every run), the tables of
   docs/study-hidden.md (derived from that file only; a test re-derives them) and the plots.

``recheck ...``: benchmarks/study_hidden_recheck.py ``run`` (the published rows retrained with
the code as it is now, against the published cells).

    .venv/bin/python benchmarks/study_hidden.py all          # every stage, then the report
    .venv/bin/python benchmarks/study_hidden.py report       # tables + plots from results

Run from the repository root. Outputs: ``robustseg-runs/study-hidden/<run>/`` (bench
directories), ``docs/study-hidden/`` (results.json, plots) and the tables in
``docs/study-hidden.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path("robustseg-runs/study-hidden")
CONFIGS = Path(__file__).parent / "study_hidden"
DOCS = Path("docs/study-hidden")
ROBUST_EPS = (0.005, 0.01, 0.02)
BASELINES = ("none", "at", "mixed-at")
DATASETS = ("camvid", "synthetic")
SEEDS = (0, 1, 2)
DEEPLAB_SEEDS = (0, 1, 2)
WORST = "worst-case"
#: The models the study trains (stage 3 is DeepLabV3 on CamVid).
MODELS = {
    "segformer": {"name": "segformer", "args": {"variant": "b0"}},
    "deeplabv3": {"name": "deeplabv3", "args": {"encoder_name": "resnet18"}},
}
#: The centre of the one-factor-at-a-time sweep (the library default before the study).
CENTRE = {
    "layers": "encoder.*",
    "distance": "mse",
    "lam": 1.0,
    "base": "mixed",
    "detach_clean": False,
}


# ---------------------------------------------------------------------------- running
def _bench(config: Any) -> None:
    from robustseg.bench import run_bench
    from robustseg.report import publish_report

    print(f"== {config.out}: {len(config.defenses)} defenses, seed {config.seed}", flush=True)
    publish_report(run_bench(config, overwrite=True, progress=False), config.out)


def _stage1_config(dataset: str) -> Any:
    from robustseg.bench.components import ComponentSpec
    from robustseg.bench.config_file import load_config

    config = load_config(CONFIGS / f"{dataset}.toml")
    if dataset != "synthetic":
        return config
    extra = []
    for distance in ("l1", "cosine", "kl", "infonce"):
        for lam in (0.1, 10.0):
            args = {**CENTRE, "distance": distance, "lam": lam}
            extra.append(
                ComponentSpec("hidden-at", args, f"hidden-at[distance={distance},lam={lam:g}]")
            )
    return config.with_overrides(
        defenses=[*(d.to_dict() for d in config.defenses), *(e.to_dict() for e in extra)]
    )


def _run_dir(dataset: str, model: str, seed: int) -> Path:
    return ROOT / f"{dataset}-{model}-seed{seed}"


def sweep(dataset: str) -> None:
    """Stage 1 (seed 0)."""
    _bench(_stage1_config(dataset))


def _specs_by_label(dataset: str) -> dict[str, dict[str, Any]]:
    return {d.display: d.to_dict() for d in _stage1_config(dataset).defenses}


def best_hidden(dataset: str, model: str = "segformer", k: int = 3) -> list[str]:
    """The ``k`` hidden-at labels with the best seed-0 robust score."""
    table = load_runs()
    scores = {
        label: robust_score(cells)
        for (ds, mdl, seed, label), cells in table.items()
        if ds == dataset and mdl == model and seed == 0 and label.startswith("hidden-at")
    }
    if not scores:
        sys.exit(f"no stage-1 results for {dataset}: run `sweep {dataset}` first")
    return sorted(scores, key=lambda label: -scores[label])[:k]


def best_over_seeds(dataset: str, model: str = "segformer") -> str:
    """The hidden-at label with the best mean robust score over the seeds it was run with."""
    table = load_runs()
    runs: dict[str, list[float]] = defaultdict(list)
    for (ds, mdl, _, label), cells in table.items():
        if ds == dataset and mdl == model and label.startswith("hidden-at"):
            runs[label].append(robust_score(cells))
    most = max(len(v) for v in runs.values())
    candidates = {label: statistics.fmean(v) for label, v in runs.items() if len(v) == most}
    return max(candidates, key=lambda label: candidates[label])


def seeds(dataset: str, seeds: tuple[int, ...] = SEEDS[1:]) -> None:
    """Stage 2: seeds 1, 2 for the baselines and the best three hidden-at settings."""
    base = _stage1_config(dataset)
    _bench(base)  # stage 1 first (all cached once it has run)
    specs = _specs_by_label(dataset)
    chosen = [*BASELINES, *best_hidden(dataset)]
    for seed in seeds:
        _bench(
            base.with_overrides(
                seed=seed,
                out=str(_run_dir(dataset, "segformer", seed)),
                defenses=[specs[label] for label in chosen],
            )
        )


def deeplab(seeds: tuple[int, ...] = DEEPLAB_SEEDS, *, baselines_only: bool = False) -> None:
    """Stage 3: DeepLabV3-ResNet18 on CamVid with the baselines and the best setting.

    ``baselines_only`` trains the baselines (they do not depend on stage 2) into the same
    cache, so that they can run while stage 2 still does.
    """
    specs = _specs_by_label("camvid")
    chosen = [*BASELINES] if baselines_only else [*BASELINES, best_over_seeds("camvid")]
    base = _stage1_config("camvid")
    for seed in seeds:
        _bench(
            base.with_overrides(
                seed=seed,
                out=str(_run_dir("camvid", "deeplabv3", seed)),
                models=[MODELS["deeplabv3"]],
                defenses=[specs[label] for label in chosen],
            )
        )


# ---------------------------------------------------------------------------- results
Key = tuple[str, str, int, str]  # dataset, model, seed, defense label


def load_runs() -> dict[Key, dict[tuple[str, float], float]]:
    """Every cell of every study run.

    Returns:
        ``{(dataset, model, seed, defense label): {(attack, eps): mIoU}}``.
    """
    table: dict[Key, dict[tuple[str, float], float]] = defaultdict(dict)
    for path in sorted(ROOT.glob("*/results.json")):
        data = json.loads(path.read_text())
        dataset = path.parent.name.split("-")[0]
        seed = data["config"]["seed"]
        for cell in data["cells"]:
            key = (dataset, cell["model"], seed, cell["defense"])
            table[key][(cell["attack"], cell["eps"])] = cell["miou"]
    return dict(table)


def robust_score(cells: dict[tuple[str, float], float]) -> float:
    """Worst-case mIoU averaged over the eps of ROBUST_EPS (NaN if a cell is missing)."""
    values = [cells.get((WORST, eps), math.nan) for eps in ROBUST_EPS]
    return statistics.fmean(values)


def compute_seconds() -> float:
    """Total measured training + evaluation time over every study run."""
    total = 0.0
    for path in sorted(ROOT.glob("*/results.json")):
        data = json.loads(path.read_text())
        total += sum(t["seconds"] for t in data["trainings"])
        cells = {c["cell_hash"]: c["seconds"] for c in data["cells"]}
        total += sum(cells.values())
    return total


def _mean_sd(values: list[float]) -> tuple[float, float]:
    mean = statistics.fmean(values)
    sd = statistics.stdev(values) if len(values) > 1 else math.nan
    return mean, sd


def _fmt(mean: float, sd: float) -> str:
    return f"{mean:.3f}" if math.isnan(sd) else f"{mean:.3f} ± {sd:.3f}"


def collect() -> dict[str, Any]:
    """The study's results in one JSON-able dict (written to docs/study-hidden/results.json).

    Every number of the doc's tables is derived from this by :func:`render_tables`.
    """
    runs = [
        {
            "dataset": ds,
            "model": model,
            "seed": seed,
            "defense": label,
            "miou": {f"{a}@{e:g}": v for (a, e), v in sorted(cells.items())},
        }
        for (ds, model, seed, label), cells in sorted(load_runs().items())
    ]
    return {
        "compute_seconds": compute_seconds(),
        "robust_eps": list(ROBUST_EPS),
        "chosen_default": chosen_default(),
        "runs": runs,
    }


def chosen_default() -> dict[str, Any] | None:
    """The hidden-at setting that became the library default, by the study's rule.

    Among the settings run with every seed on both datasets (SegFormer), the one with the
    highest robust score averaged over seeds and then over the datasets.
    """
    table = load_runs()
    scores: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for (ds, model, _, label), cells in table.items():
        if model == "segformer" and label.startswith("hidden-at"):
            scores[label][ds].append(robust_score(cells))
    complete = {
        label: statistics.fmean(statistics.fmean(by_ds[ds]) for ds in DATASETS)
        for label, by_ds in scores.items()
        if all(len(by_ds.get(ds, [])) == len(SEEDS) for ds in DATASETS)
    }
    if not complete:
        return None
    label = max(complete, key=lambda x: complete[x])
    return {
        "label": label,
        "score": complete[label],
        "args": _specs_by_label("camvid")[label]["args"],
    }


def cells_from(miou: dict[str, float]) -> dict[tuple[str, float], float]:
    """``{"attack@eps": mIoU}`` (the results files' form) as ``{(attack, eps): mIoU}``."""
    cells = {}
    for key, value in miou.items():
        attack, eps = key.rsplit("@", 1)
        cells[(attack, float(eps))] = value
    return cells


def _table_from(summary: dict[str, Any]) -> dict[Key, dict[tuple[str, float], float]]:
    return {
        (run["dataset"], run["model"], run["seed"], run["defense"]): cells_from(run["miou"])
        for run in summary["runs"]
    }


def _order(label: str) -> tuple[int, int, str]:
    if label in BASELINES:
        return (0, BASELINES.index(label), "")
    return (1, 0 if label == "hidden-at" else 1, label)


def _verdict(diff: float, spread: float) -> str:
    if math.isnan(spread) or abs(diff) < spread:
        return f"{diff:+.3f} (no difference)"
    return f"{diff:+.3f} ({'better' if diff > 0 else 'worse'})"


def render_tables(summary: dict[str, Any]) -> str:
    """The Markdown tables of docs/study-hidden.md, from :func:`collect`'s dict only."""
    table = _table_from(summary)
    lines: list[str] = []
    attacks = ("pgd", "segpgd", "cospgd", WORST)
    for dataset in DATASETS:
        for model in ("segformer", "deeplabv3"):
            labels = sorted({k[3] for k in table if k[:2] == (dataset, model)}, key=_order)
            seed0 = [label for label in labels if (dataset, model, 0, label) in table]
            if seed0 and model == "segformer":
                lines.append(f"\n#### {dataset}, SegFormer-B0, seed 0: every setting\n")
                header = ["defense", "clean"]
                header += [
                    f"{'worst' if a == WORST else a} {e:g}" for e in ROBUST_EPS for a in attacks
                ]
                header.append("robust")
                lines.append("| " + " | ".join(header) + " |")
                lines.append("|---|" + "---:|" * (len(header) - 1))
                for label in seed0:
                    cells = table[(dataset, model, 0, label)]
                    row = [f"`{label}`", f"{cells[('pgd', 0.0)]:.3f}"]
                    row += [f"{cells[(a, e)]:.3f}" for e in ROBUST_EPS for a in attacks]
                    row.append(f"**{robust_score(cells):.3f}**")
                    lines.append("| " + " | ".join(row) + " |")
            multi = [x for x in labels if sum((dataset, model, s, x) in table for s in SEEDS) > 1]
            if not multi:
                continue
            name = "SegFormer-B0" if model == "segformer" else "DeepLabV3-ResNet18"
            lines.append(f"\n#### {dataset}, {name}: mean ± sd over seeds\n")
            header = ["defense", "seeds", "clean"]
            header += [f"worst-case {e:g}" for e in ROBUST_EPS]
            header += ["robust", "robust vs at", "robust vs mixed-at"]
            lines.append("| " + " | ".join(header) + " |")
            lines.append("|---|" + "---:|" * (len(header) - 1))
            stats = {}
            for label in multi:
                runs = [
                    table[(dataset, model, s, label)]
                    for s in SEEDS
                    if (dataset, model, s, label) in table
                ]
                stats[label] = (runs, _mean_sd([robust_score(r) for r in runs]))
            for label in multi:
                runs, (mean, sd) = stats[label]
                row = [
                    f"`{label}`",
                    str(len(runs)),
                    _fmt(*_mean_sd([r[("pgd", 0.0)] for r in runs])),
                ]
                row += [_fmt(*_mean_sd([r[(WORST, e)] for r in runs])) for e in ROBUST_EPS]
                row.append(f"**{_fmt(mean, sd)}**")
                for ref in ("at", "mixed-at"):
                    if label in BASELINES or ref not in stats:
                        row.append("")
                        continue
                    ref_mean, ref_sd = stats[ref][1]
                    # Same seed = same data and initialisation: count the paired wins too.
                    pairs = [
                        (robust_score(table[(dataset, model, s, label)]), robust_score(table[r]))
                        for s in SEEDS
                        if (dataset, model, s, label) in table
                        and (r := (dataset, model, s, ref)) in table
                    ]
                    wins = sum(a > b for a, b in pairs)
                    verdict = _verdict(mean - ref_mean, max(sd, ref_sd))
                    row.append(f"{verdict}, {wins}/{len(pairs)} seeds")
                lines.append("| " + " | ".join(row) + " |")
    minutes = summary["compute_seconds"] / 60
    lines.append(
        f"\nTotal measured compute of the study (training + evaluation): {minutes:.0f} min."
    )
    return "\n".join(lines).strip() + "\n"


BEGIN, END = (
    "<!-- study tables: begin (benchmarks/study_hidden.py report) -->",
    "<!-- study tables: end -->",
)


def report() -> None:
    """Write docs/study-hidden/results.json, the tables in docs/study-hidden.md, the plots."""
    from _doc_blocks import publish, require_runs  # benchmarks/ is on sys.path as a script

    require_runs(ROOT, "run the study first")
    summary = collect()
    tables = render_tables(summary)
    publish(summary, DOCS / "results.json", tables, Path("docs/study-hidden.md"), (BEGIN, END))
    _plots(_table_from(summary))


def _plots(table: dict[Key, dict[tuple[str, float], float]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seed0 = {k[3]: v for k, v in table.items() if k[:3] == ("synthetic", "segformer", 0)}
    if not seed0:
        return
    # Robust mIoU against lambda, one line per distance.
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, zoom in zip(axes, (False, True), strict=True):
        for distance in ("mse", "l1", "cosine", "kl", "infonce"):
            points = sorted(
                (lam, robust_score(cells))
                for label, cells in seed0.items()
                if (lam := _lambda_of(label, distance)) is not None
            )
            if points:
                ax.plot(*zip(*points, strict=True), marker="o", label=distance)
        for name, style in (("at", "--"), ("mixed-at", ":")):
            if name in seed0:
                ax.axhline(robust_score(seed0[name]), linestyle=style, color="grey", label=name)
        ax.set_xscale("log")
        ax.set_xlabel("lambda")
        ax.set_ylabel("robust mIoU (worst case, mean over eps)")
        if zoom:
            reference = robust_score(seed0["at"]) if "at" in seed0 else 0.75
            ax.set_ylim(reference - 0.03, reference + 0.04)
            ax.set_title("the same, zoomed in")
        else:
            ax.set_title("synthetic-indoor, SegFormer-B0, seed 0")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(DOCS / "lambda.png", dpi=110)
    plt.close(fig)
    # Per-layer bars.
    layer_labels = [
        ("stage1", "hidden-at[layers=stage1]"),
        ("stage2", "hidden-at[layers=stage2]"),
        ("stage3", "hidden-at[layers=stage3]"),
        ("stage4", "hidden-at[layers=stage4]"),
        ("stage3+4", "hidden-at[layers=stage3+4]"),
        ("all", "hidden-at"),
        ("decoder", "hidden-at[layers=decoder]"),
    ]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for ax, dataset in zip(axes, DATASETS, strict=True):
        runs = {k[3]: v for k, v in table.items() if k[:3] == (dataset, "segformer", 0)}
        present = [(name, runs[label]) for name, label in layer_labels if label in runs]
        if not present:
            continue
        values = [robust_score(cells) for _, cells in present]
        ax.bar([name for name, _ in present], values, color="tab:blue")
        for name, style in (("at", "--"), ("mixed-at", ":")):
            if name in runs:
                ax.axhline(robust_score(runs[name]), linestyle=style, color="grey", label=name)
        ax.set_ylim(min(values) - 0.02, max(values) + 0.01)
        ax.set_ylabel("robust mIoU")
        ax.set_title(f"{dataset}: tapped layers (mse, lambda 1, seed 0)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(DOCS / "layers.png", dpi=110)
    plt.close(fig)
    # Clean vs robust trade-off, both datasets.
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, dataset in zip(axes, DATASETS, strict=True):
        runs = {k[3]: v for k, v in table.items() if k[:3] == (dataset, "segformer", 0)}
        # A collapsed model (one class everywhere) would squash the rest: note it instead.
        off = sorted(label for label, cells in runs.items() if cells[("pgd", 0.0)] < 0.5)
        for label, cells in runs.items():
            if label in off:
                continue
            point = (cells[("pgd", 0.0)], robust_score(cells))
            if label in BASELINES:
                ax.scatter(*point, color="tab:red", s=22)
                ax.annotate(label, point, fontsize=7)
            elif label == "hidden-at[detach]":
                ax.scatter(*point, color="tab:green", marker="*", s=90)
                ax.annotate("detach (new default)", point, fontsize=7)
            else:
                ax.scatter(*point, color="tab:blue", s=14)
                if label == "hidden-at":
                    ax.annotate("hidden-at (old default)", point, fontsize=7)
        ax.set_xlabel("clean mIoU")
        ax.set_ylabel("robust mIoU")
        title = f"{dataset}, SegFormer-B0, seed 0"
        if off:
            title += f"\n(off the plot: {', '.join(off)})"
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(DOCS / "tradeoff.png", dpi=110)
    plt.close(fig)


def _lambda_of(label: str, distance: str) -> float | None:
    """Lambda of a stage-1 label on the given distance's lambda line (None if not on it)."""
    if distance == "mse":
        if label == "hidden-at":
            return 1.0
        if label.startswith("hidden-at[lam="):
            return float(label[len("hidden-at[lam=") : -1])
        return None
    if label == f"hidden-at[distance={distance}]":
        return 1.0
    prefix = f"hidden-at[distance={distance},lam="
    if label.startswith(prefix):
        return float(label[len(prefix) : -1])
    return None


def main() -> None:
    if sys.argv[1:2] == ["recheck"]:  # the same as study_hidden_recheck.py run
        import study_hidden_recheck

        study_hidden_recheck.main(["run", *sys.argv[2:]])
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage", choices=["sweep", "seeds", "deeplab", "report", "all"])
    parser.add_argument("dataset", nargs="?", choices=DATASETS)
    parser.add_argument("--baselines-only", action="store_true", help="deeplab: only the baselines")
    parser.add_argument(
        "--seeds",
        default=None,
        help="seeds / deeplab: the seeds to run (several processes can split them)",
    )
    args = parser.parse_args()
    chosen = None if args.seeds is None else tuple(int(s) for s in args.seeds.split(","))
    if args.stage in ("sweep", "seeds") and args.dataset is None:
        parser.error(f"`{args.stage}` needs a dataset: {', '.join(DATASETS)}")
    if args.stage == "sweep":
        sweep(args.dataset)
    elif args.stage == "seeds":
        seeds(args.dataset, chosen or SEEDS[1:])
    elif args.stage == "deeplab":
        deeplab(chosen or DEEPLAB_SEEDS, baselines_only=args.baselines_only)
    elif args.stage == "report":
        report()
    else:
        sweep("camvid")
        seeds("camvid")
        sweep("synthetic")
        seeds("synthetic")
        deeplab()
        report()


if __name__ == "__main__":
    main()
