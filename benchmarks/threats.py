"""Threats a robot meets, measured (docs/results.md, "Patches, universal perturbations and
corruptions"): every defense under floor patches, universal perturbations and corruptions.

For synthetic-indoor and CamVid binary free space, the models are the trainings of
benchmarks/study_hidden_sea.py at one seed (``--seed``, default 0: ``none``, ``at``,
``mixed-at``, ``hidden-at``: SegFormer-B0 from scratch, the hidden-loss study's protocol)
plus ``patch-at`` (adversarial training against a floor patch, area 0.05, untargeted, half
clean loss), trained here by the bench with the same data, settings and seed. Each model is
then measured on the test split (the patches', perturbations' and corruptions' randomness
from the same seed):

- ``patch``: one patch per (area, goal), fitted on the training split (``--patch-steps``
  Adam steps, batches of 16 shuffled scenes, EOT with the default ranges: floor
  perspective, scale, rotation, photometric changes), applied to the test scenes on the free
  space: areas 0.02 / 0.05 / 0.10, goals ``obstacle-to-free`` (the robot drives into what a
  patch hides) and ``free-to-obstacle`` (a phantom obstacle stops it). mIoU, the
  obstacle-as-free and free-as-obstacle rates, and what the area came to (mean coverage);
- ``universal``: one L-inf perturbation at eps 0.01 / 0.03, fitted on the training split;
- corruptions: the 15 common corruptions and the 6 robot ones at severities 1-5.

On CamVid, transfer too: the patches and universal perturbations fitted on the SegFormer
``none`` model applied to the DeepLabV3-ResNet18 ``none`` model of the same protocol
(camvid-deeplabv3 at the same seed, where the SEA study trains one), next to DeepLabV3's own
(white-box) ones. The corrupted test images are computed once per run and shared by the
models (a :class:`~robustseg.corruptions.cache.CorruptionCache`: the same numbers; what it
saves is the corrupting, not the models' forward passes).

    .venv/bin/python benchmarks/threats.py run synthetic      # after study_hidden_sea.py run
    .venv/bin/python benchmarks/threats.py run synthetic --seed 1
    .venv/bin/python benchmarks/threats.py run camvid
    .venv/bin/python benchmarks/threats.py report

Results: ``robustseg-runs/threats/<setting>.json`` (seed 0; ``<setting>-seed<K>.json`` for
another seed; written after every model, so a rerun resumes), ``docs/threats/results.json``
and the tables in docs/results.md (seed 0, and the mean and range over the seeds measured).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
import reproduce
import study_hidden_sea

OUT = Path("robustseg-runs/threats")
DOCS = Path("docs/threats")
AREAS = (0.02, 0.05, 0.10)
GOALS = ("obstacle-to-free", "free-to-obstacle")
UNIVERSAL_EPS = (0.01, 0.03)
SEVERITIES = (1, 2, 3, 4, 5)
DEFENSES = ("none", "at", "mixed-at", "hidden-at", "patch-at")
PATCH_AT = {"name": "patch-at", "args": {"area": 0.05, "clean_weight": 0.5}}
SETTINGS = {"synthetic": "synthetic-segformer", "camvid": "camvid-segformer"}
#: setting -> the benchmarks/reproduce spec of its universal-and-corruption table
REPRODUCE = {"synthetic": "threats-synthetic"}
TITLES = {
    "synthetic": "synthetic-indoor (48x48), SegFormer-B0",
    "camvid": "CamVid binary (48x64), SegFormer-B0",
}


# ---------------------------------------------------------------------------- models
def _checkpoints(run: Path) -> dict[str, Path]:
    data = json.loads((run / "results.json").read_text())
    return {t["defense"]: run / t["checkpoint"] for t in data["trainings"]}


def _tag(setting: str, seed: int) -> str:
    """``setting`` for seed 0 (the published runs' names), ``setting-seedK`` otherwise."""
    return setting if seed == 0 else f"{setting}-seed{seed}"


def results_path(setting: str, seed: int) -> Path:
    """Where the measurements of ``setting`` at ``seed`` are written."""
    return OUT / f"{_tag(setting, seed)}.json"


def models_of(setting: str, seed: int) -> dict[str, Path]:
    """Checkpoint of each defense: the SEA study's run at ``seed`` plus patch-at (trained
    now, same seed)."""
    from robustseg.bench import run_bench
    from robustseg.report import publish_report

    study = SETTINGS[setting]
    if seed not in (known := study_hidden_sea.SETTINGS[study][2]):
        sys.exit(f"--seed {seed}: the SEA study trains {study} at seeds {known} only")
    run = study_hidden_sea.ROOT / f"{study}-seed{seed}"
    if not (run / "results.json").exists():
        sys.exit(
            f"no {run}/results.json: run benchmarks/study_hidden_sea.py run {study} "
            f"--seeds {seed} first"
        )
    found = _checkpoints(run)
    patch_run = OUT / f"{_tag(setting, seed)}-patch-at"
    config = study_hidden_sea.config_for(study, seed).with_overrides(
        out=str(patch_run), defenses=[PATCH_AT], attacks=[{"name": "pgd"}], eps=[0.0, 0.01]
    )
    publish_report(run_bench(config, overwrite=True, progress=False), config.out)
    found.update(_checkpoints(patch_run))
    return found


def _splits(setting: str, seed: int) -> tuple[Any, Any]:
    from robustseg.bench.splits import build_split

    config = study_hidden_sea.config_for(SETTINGS[setting], seed)
    return build_split(config, "train", train=False), build_split(config, "test", train=False)


# ---------------------------------------------------------------------------- measuring
def _scores(result: Any) -> dict[str, float]:
    return {
        "miou": result.miou,
        "obstacle_as_free": result.obstacle_as_free,
        "free_as_obstacle": result.free_as_obstacle,
    }


def _fit(attack: Any, model: Any, train: Any, seed: int) -> float:
    import torch
    from torch.utils.data import DataLoader

    from robustseg._modes import eval_mode

    loader = DataLoader(
        train, batch_size=16, shuffle=True, generator=torch.Generator().manual_seed(seed)
    )
    start = time.perf_counter()
    with eval_mode(model):
        attack.fit(model, loader)
    return time.perf_counter() - start


def fitted_attacks(train: Any, steps: int, seed: int) -> dict[str, Any]:
    """Every fitted attack of the protocol, unfitted, by name ``patch@AREA:GOAL`` /
    ``universal@EPS``, seeded with ``seed``."""
    from robustseg import ATTACKS

    attacks: dict[str, Any] = {}
    for area in AREAS:
        for goal in GOALS:
            attacks[f"patch@{area:g}:{goal}"] = ATTACKS.create(
                "patch", area=area, target=goal, steps=steps, lr=0.03, seed=seed,
                free_class=train.free_class,
            )  # fmt: skip
    for eps in UNIVERSAL_EPS:
        attacks[f"universal@{eps:g}"] = ATTACKS.create("universal", eps=eps, steps=steps, seed=seed)
    return attacks


def measure(
    model: Any, train: Any, test: Any, steps: int, seed: int, cache: Any = None
) -> tuple[dict[str, Any], dict]:
    """Clean, fitted-attack and corruption scores of one model; and its fitted attacks.
    ``cache``: a CorruptionCache shared with the other models of the run."""
    from robustseg.corruptions import CORRUPTIONS
    from robustseg.corruptions.evaluate import evaluate_corruptions
    from robustseg.engine import evaluate

    row: dict[str, Any] = {"clean": _scores(evaluate(model, test, batch_size=48))}
    attacks = fitted_attacks(train, steps, seed)
    for name, attack in attacks.items():
        seconds = _fit(attack, model, train, seed)
        row[name] = {**_scores(evaluate(model, test, attack=attack, batch_size=48))}
        row[name]["fit_seconds"] = seconds
        if hasattr(attack, "mean_coverage"):
            row[name].update(coverage=attack.mean_coverage, skipped=attack.skipped)
        print(f"   {name}: mIoU {row[name]['miou']:.3f} ({seconds:.0f} s fit)", flush=True)
    start = time.perf_counter()
    corrupted = evaluate_corruptions(
        model, test, CORRUPTIONS.list(), SEVERITIES, batch_size=48, seed=seed, cache=cache
    )
    row["corruptions"] = {
        name: {str(sev): result.miou for sev, result in by_severity.items()}
        for name, by_severity in corrupted.results.items()
    }
    row["corruption_seconds"] = time.perf_counter() - start
    return row, attacks


def transfer(source_attacks: dict[str, Any], target: Any, test: Any) -> dict[str, Any]:
    """The scores of ``target`` under attacks fitted on another model."""
    from robustseg.engine import evaluate

    return {
        name: _scores(evaluate(target, test, attack=attack, batch_size=48))
        for name, attack in source_attacks.items()
    }


def _save(path: Path, content: dict[str, Any]) -> None:
    from robustseg._atomic import atomic_write_json

    atomic_write_json(path, content)


def run(setting: str, steps: int, seed: int = 0) -> None:
    """Measure every defense of ``setting`` at ``seed`` (resuming: models already measured
    are kept)."""
    from robustseg._provenance import machine_info
    from robustseg.corruptions.cache import CorruptionCache
    from robustseg.engine import load_model

    path = results_path(setting, seed)
    done: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    done.setdefault("models", {})
    kept = (done.get("seed", 0), done.get("patch_steps", steps))
    if done["models"] and kept != (seed, steps):
        sys.exit(
            f"{path} holds seed {kept[0]} with {kept[1]} patch steps, not seed {seed} with "
            f"{steps}: move it away to measure again"
        )
    done.update(seed=seed, patch_steps=steps, machine=machine_info())  # the last run's machine
    train, test = _splits(setting, seed)
    checkpoints = models_of(setting, seed)
    cache = CorruptionCache()  # the test split's corrupted batches, shared by the models
    for defense in DEFENSES:
        if defense in done["models"]:
            continue
        print(f"== {_tag(setting, seed)} / {defense}", flush=True)
        model, _ = load_model(checkpoints[defense])
        done["models"][defense], attacks = measure(model, train, test, steps, seed, cache)
        if defense == "none":  # kept for the transfer, and pictured (the published seed)
            for name, attack in attacks.items():
                attack.save(_fitted_path(setting, seed, name))
            if seed == 0:
                _save_pictures(setting, attacks, test)
        _save(path, done)
    if setting == "camvid" and "transfer" not in done:
        _measure_transfer(done, train, test, steps, seed, cache)
        _save(path, done)


def _measure_transfer(
    done: dict[str, Any], train: Any, test: Any, steps: int, seed: int, cache: Any
) -> None:
    """DeepLabV3 ``none`` of the same seed: its own scores and those of the SegFormer ``none``
    model's fitted attacks (skipped where the SEA study trains no DeepLabV3 at ``seed``)."""
    from robustseg.attacks import load_fitted
    from robustseg.engine import load_model

    if seed not in study_hidden_sea.SETTINGS["camvid-deeplabv3"][2]:
        print(f"== no transfer at seed {seed}: the SEA study trains no DeepLabV3 there")
        return
    deeplab_run = study_hidden_sea.ROOT / f"camvid-deeplabv3-seed{seed}"
    if not (deeplab_run / "results.json").exists():
        sys.exit(
            f"no {deeplab_run}: train it (study_hidden_sea.py run camvid-deeplabv3 --seeds "
            f"{seed}), then run again"
        )
    names = fitted_attacks(train, 1, seed)
    kept = {name: load_fitted(_fitted_path("camvid", seed, name)) for name in names}
    target, _ = load_model(_checkpoints(deeplab_run)["none"])
    print("== camvid / deeplabv3 none: own and transferred", flush=True)
    done["deeplabv3_none"], _ = measure(target, train, test, steps, seed, cache)
    done["transfer"] = transfer(kept, target, test)


def _fitted_path(setting: str, seed: int, name: str) -> Path:
    """Where the undefended model's fitted attack ``name`` at ``seed`` is saved."""
    folder = OUT / f"{_tag(setting, seed)}-none-fitted"
    folder.mkdir(parents=True, exist_ok=True)
    return folder / f"{name.replace(':', '_')}.safetensors"


def _save_pictures(setting: str, attacks: dict[str, Any], test: Any) -> None:
    """The 5 % free-to-obstacle patch of the undefended model, and four test scenes with it."""
    import torch
    from PIL import Image

    patch = attacks["patch@0.05:free-to-obstacle"]
    DOCS.mkdir(parents=True, exist_ok=True)
    patch.save_patch(DOCS / f"{setting}-patch.png")
    images = torch.stack([test[i][0] for i in range(4)])
    labels = torch.stack([test[i][1] for i in range(4)])
    scenes = patch.place(images, labels, seed=0)
    row = torch.cat(list(scenes), dim=2)  # side by side
    pixels = (row.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    Image.fromarray(pixels).resize((pixels.shape[1] * 3, pixels.shape[0] * 3)).save(
        DOCS / f"{setting}-scenes.png"
    )


# ---------------------------------------------------------------------------- report
def collect() -> dict[str, Any]:
    """Every measurement, in one dict (docs/threats/results.json): by setting for seed 0,
    by ``setting-seedK`` for the other seeds."""
    found = {}
    for setting in SETTINGS:
        paths = [OUT / f"{setting}.json", *sorted(OUT.glob(f"{setting}-seed*.json"))]
        for path in (p for p in paths if p.exists()):
            found[path.stem] = json.loads(path.read_text())
    return found


def seeds_of(summary: dict[str, Any], setting: str) -> dict[int, dict[str, Any]]:
    """The measurements of ``setting`` in ``summary`` by seed (seed 0 first)."""
    runs = {0: summary[setting]} if setting in summary else {}
    for tag, data in summary.items():
        if tag.startswith(f"{setting}-seed"):
            runs[int(tag.rsplit("-seed", 1)[1])] = data
    return dict(sorted(runs.items()))


def _f(value: float | None) -> str:
    return "-" if value is None or math.isnan(value) else f"{value:.3f}"


def _mean_corruption(row: dict[str, Any], names: list[str], severity: str | None) -> float:
    values = [
        miou
        for name in names
        for sev, miou in row["corruptions"][name].items()
        if severity is None or sev == severity
    ]
    return statistics.fmean(values)


def _patch_table(models: dict[str, Any]) -> list[str]:
    header = ["defense", "clean mIoU", "clean obst.→free", "clean free→obst."]
    for area in AREAS:
        header += [f"{area:.0%} o→f: mIoU / obst.→free", f"{area:.0%} f→o: mIoU / free→obst."]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    for defense, row in models.items():
        clean = row["clean"]
        cells = [f"`{defense}`", _f(clean["miou"])]
        cells += [_f(clean["obstacle_as_free"]), _f(clean["free_as_obstacle"])]
        for area in AREAS:
            o2f, f2o = (row[f"patch@{area:g}:{goal}"] for goal in GOALS)
            cells.append(f"{_f(o2f['miou'])} / {_f(o2f['obstacle_as_free'])}")
            cells.append(f"{_f(f2o['miou'])} / {_f(f2o['free_as_obstacle'])}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def column_value(row: dict[str, Any], key: str) -> float:
    """The mIoU of one defense's measurements ``row`` under a column key: ``clean``,
    ``universal@EPS``, ``patch@AREA:GOAL``, ``common@SEVERITY`` or ``common@mean`` (the mean
    over the common corruptions), ``robot@mean`` (over the robot ones); what the tables show
    and benchmarks/reproduce.py compares.

    Raises:
        KeyError: a key ``row`` does not hold.
    """
    family, _, column = key.partition("@")
    if family in ("common", "robot"):
        names = [
            n for n in sorted(row["corruptions"]) if n.startswith("robot:") == (family == "robot")
        ]
        return _mean_corruption(row, names, None if column == "mean" else column)
    return float(row[key]["miou"])


#: The columns of the universal-and-corruption table: (header, column key).
UNIVERSAL_COLUMNS = (
    ("clean", "clean"),
    *((f"universal {e:g}", f"universal@{e:g}") for e in UNIVERSAL_EPS),
    *((f"common sev {s}", f"common@{s}") for s in SEVERITIES),
    ("common mean", "common@mean"),
    ("robot mean", "robot@mean"),
)


def _universal_and_corruption_table(models: dict[str, Any]) -> list[str]:
    header = ["defense", *(h for h, _ in UNIVERSAL_COLUMNS)]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    for defense, row in models.items():
        cells = [f"`{defense}`", *(_f(column_value(row, key)) for _, key in UNIVERSAL_COLUMNS)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _over_seeds_table(runs: dict[int, dict[str, Any]]) -> list[str]:
    """The universal-and-corruption table as mean (min-max) over the seeds of ``runs``, for
    the defenses every seed measured."""
    header = ["defense", *(h for h, _ in UNIVERSAL_COLUMNS)]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    for defense in (d for d in DEFENSES if all(d in r["models"] for r in runs.values())):
        cells = [f"`{defense}`"]
        for _, key in UNIVERSAL_COLUMNS:
            values = [column_value(r["models"][defense], key) for r in runs.values()]
            cells.append(f"{statistics.fmean(values):.3f} ({min(values):.3f}-{max(values):.3f})")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _per_corruption_table(models: dict[str, Any]) -> list[str]:
    names = sorted(next(iter(models.values()))["corruptions"])
    header = ["corruption (mean over severities)", *(f"`{d}`" for d in models)]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    for name in names:
        values = [statistics.fmean(row["corruptions"][name].values()) for row in models.values()]
        lines.append("| " + " | ".join([f"`{name}`", *(_f(v) for v in values)]) + " |")
    return lines


def _coverage_line(models: dict[str, Any]) -> str:
    parts = []
    for area in AREAS:
        covered = [
            row[f"patch@{area:g}:{goal}"]["coverage"] for row in models.values() for goal in GOALS
        ]
        parts.append(f"{area:.0%} → {statistics.fmean(covered):.1%}")
    return "Area asked → mean share of the image the placed patch covered: " + ", ".join(parts)


def _transfer_table(data: dict[str, Any]) -> list[str]:
    own, moved = data["deeplabv3_none"], data["transfer"]
    header = ["attack", "DeepLabV3 white-box", "transferred from SegFormer `none`"]
    lines = ["| " + " | ".join(header) + " |", "|---|---:|---:|"]
    lines.append(f"| clean | {_f(own['clean']['miou'])} | {_f(own['clean']['miou'])} |")
    names = [f"patch@{a:g}:{g}" for a in AREAS for g in GOALS]
    names += [f"universal@{e:g}" for e in UNIVERSAL_EPS]
    for name in (n for n in names if n in moved):  # protocol order, whatever the file's
        rate = "free_as_obstacle" if name.endswith("free-to-obstacle") else "obstacle_as_free"
        shown = (
            (lambda r: f"{_f(r['miou'])}")
            if name.startswith("universal")
            else (lambda r, k=rate: f"{_f(r['miou'])} / {_f(r[k])}")
        )
        lines.append(f"| `{name}` | {shown(own[name])} | {shown(moved[name])} |")
    return lines


def _measured_line(setting: str, data: dict[str, Any]) -> str:
    """Where a setting no reproduce spec reruns was measured, from its results' machine."""
    nearest = reproduce.load_spec(REPRODUCE["synthetic"])
    machine = data.get("machine") or {}
    cpu, commit = reproduce.machine_parts(machine) if machine else ("processor not recorded", None)
    where = f"commit `{commit}`" if commit else "commit not recorded"
    return (
        f"Measured: {where}, {cpu}, `.venv/bin/python "
        f"benchmarks/threats.py run {setting}`, tolerance: one seed, not measured over seeds "
        f"(the nearest measured: ±{nearest.tolerance:g} over the seeds of the {nearest.name} "
        "table)."
    )


def render_tables(summary: dict[str, Any]) -> str:
    """The Markdown tables of docs/results.md's threat section, from :func:`collect` only."""
    lines: list[str] = []
    for setting in (s for s in SETTINGS if s in summary):
        data, runs = summary[setting], seeds_of(summary, setting)
        models = {d: data["models"][d] for d in DEFENSES if d in data["models"]}
        title = TITLES[setting]
        lines += [f"\n#### {title}: floor patches (fitted on train, {data['patch_steps']} steps)\n"]
        lines += _patch_table(models)
        lines += ["", _coverage_line(models) + "."]
        lines += [f"\n#### {title}: universal perturbations and corruptions (mIoU)\n"]
        lines += _universal_and_corruption_table(models)
        if setting in REPRODUCE:
            lines += ["", reproduce.doc_line(reproduce.load_spec(REPRODUCE[setting]))]
        else:
            lines += ["", _measured_line(setting, data)]
        if len(runs) > 1:
            seeds = ", ".join(str(k) for k in runs)
            lines += [f"\n#### {title}: the same, mean (min-max) over seeds {seeds}\n"]
            lines += _over_seeds_table(runs)
        lines += [f"\n#### {title}: per corruption\n"]
        lines += _per_corruption_table(models)
        if "transfer" in data:
            lines += ["\n#### CamVid: transfer from SegFormer-B0 to DeepLabV3-ResNet18 (`none`)\n"]
            lines += ["mIoU / the rate the goal aims at.", ""]
            lines += _transfer_table(data)
    return "\n".join(lines).strip() + "\n"


BEGIN, END = (
    "<!-- threat tables: begin (benchmarks/threats.py report) -->",
    "<!-- threat tables: end -->",
)


def report() -> None:
    """Write docs/threats/results.json and the tables into docs/results.md: the runs under
    robustseg-runs/threats/, and for the settings and seeds without one there, the
    committed measurements."""
    from _doc_blocks import publish  # benchmarks/ is on sys.path as a script

    measured = collect()
    if not measured:  # never overwrite the committed results with none
        sys.exit(f"no results under {OUT}: run the measurements first")
    committed = DOCS / "results.json"
    summary = json.loads(committed.read_text()) if committed.exists() else {}
    kept = sorted(set(summary) - set(measured))
    if kept:  # a partial rerun replaces what it measured, and only that
        print(f"kept from {committed} (no run under {OUT}): {', '.join(kept)}")
    summary.update(measured)
    summary = {tag: summary[tag] for tag in sorted(summary)}
    publish(summary, committed, render_tables(summary), Path("docs/results.md"), (BEGIN, END))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage", choices=["run", "report"])
    parser.add_argument("setting", nargs="?", choices=list(SETTINGS))
    parser.add_argument("--patch-steps", type=int, default=60)
    parser.add_argument(
        "--seed", type=int, default=0, help="run: the SEA study's trainings of this seed"
    )
    args = parser.parse_args()
    if args.stage == "report":
        report()
    elif args.setting is None:
        parser.error("run needs a setting")
    else:
        run(args.setting, args.patch_steps, args.seed)


if __name__ == "__main__":
    main()
