"""The hidden-loss question re-asked under SEA (docs/study-hidden.md, "Under SEA").

The final comparison of the hidden-loss study (``none``, ``at``, ``mixed-at`` and the chosen
``hidden-at``, the library default) is trained again and attacked at eps 0.005, 0.01 and
0.02 by PGD-10 (the paper's kind of evaluation, the bench default) and by ``sea`` (the SEA
ensemble: APGD with balanced-masked-CE, masked-CE and JS over the 2 / 1.5 / 1 eps
schedule); the bench's ``worst-case`` row is per image the worst of the two. Settings:

- ``camvid-segformer``, ``synthetic-segformer``, ``camvid-deeplabv3`` (ResNet18): the
  study's from-scratch protocol (benchmarks/study_hidden/*.toml), seeds 0, 1, 2;
- ``finetune``: benchmarks/camvid_finetune.toml (SegFormer-B0 fine-tuned from the CamVid
  pretrained model, binary free space: the setting where the undefended model loses more
  than 10 mIoU points at eps 0.01 under PGD), seed 0;
- ``multiclass``: the same fine-tuning on CamVid's 11 classes, seed 0.

    .venv/bin/python benchmarks/study_hidden_sea.py run camvid-segformer synthetic-segformer
    .venv/bin/python benchmarks/study_hidden_sea.py report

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
        (0, 1, 2),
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
    from robustseg.bench.config import load_config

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

    for setting in settings:
        for seed in SETTINGS[setting][2]:
            if seeds is not None and seed not in seeds:
                continue
            config = config_for(setting, seed)
            print(f"== {config.out}", flush=True)
            run_bench(config, overwrite=True, progress=False)


# ---------------------------------------------------------------------------- results
def collect() -> dict[str, Any]:
    """Every cell of every run, in one JSON-able dict (docs/study-hidden/sea.json)."""
    runs = []
    seconds = 0.0
    for path in sorted(ROOT.glob("*/results.json")):
        data = json.loads(path.read_text())
        setting = path.parent.name.rsplit("-seed", 1)[0]
        seconds += sum(t["seconds"] for t in data["trainings"])
        seconds += sum(c["seconds"] for c in data["cells"])
        by_defense: dict[str, dict[str, float]] = {}
        for cell in data["cells"]:
            by_defense.setdefault(cell["defense"], {})[f"{cell['attack']}@{cell['eps']:g}"] = cell[
                "miou"
            ]
        for defense, miou in sorted(by_defense.items()):
            seed = data["config"]["seed"]
            runs.append({"setting": setting, "seed": seed, "defense": defense, "miou": miou})
    return {
        "compute_seconds": seconds,
        "robust_eps": list(ROBUST_EPS),
        "sea_steps": SEA_STEPS,
        "runs": runs,
    }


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
    minutes = summary["compute_seconds"] / 60
    lines.append(
        f"\nSEA ran {summary['sea_steps']} iterations per loss. Total measured compute "
        f"(training + evaluation): {minutes:.0f} min."
    )
    return "\n".join(lines).strip() + "\n"


BEGIN, END = (
    "<!-- sea tables: begin (benchmarks/study_hidden_sea.py report) -->",
    "<!-- sea tables: end -->",
)


def report() -> None:
    """Write docs/study-hidden/sea.json and the tables into docs/study-hidden.md."""
    from _doc_blocks import replace_block  # benchmarks/ is on sys.path as a script

    summary = collect()
    DOCS.mkdir(parents=True, exist_ok=True)
    (DOCS / "sea.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    tables = render_tables(summary)
    replace_block(Path("docs/study-hidden.md"), BEGIN, END, tables)
    print(tables)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage", choices=["run", "report"])
    parser.add_argument("settings", nargs="*", help=f"run: any of {', '.join(SETTINGS)}")
    parser.add_argument("--seeds", default=None, help="run: only these seeds (e.g. 0,1)")
    args = parser.parse_args()
    if args.stage == "report":
        report()
        return
    unknown = [s for s in args.settings if s not in SETTINGS]
    if unknown or not args.settings:
        sys.exit(f"run: name settings among {', '.join(SETTINGS)} (got {args.settings})")
    chosen = None if args.seeds is None else tuple(int(s) for s in args.seeds.split(","))
    run(args.settings, chosen)


if __name__ == "__main__":
    main()
