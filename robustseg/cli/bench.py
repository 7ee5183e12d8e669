"""``robustseg bench [CONFIG.toml]``: the eps-by-defense mIoU matrix, cached and resumable."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from robustseg.cli._options import (
    DataRootOption,
    ImageSizeOption,
    NoProgressOption,
    parse_assignments,
    parse_eps,
    parse_image_size,
)
from robustseg.cli.eval import MaxMemoryOption
from robustseg.errors import ConfigError

if TYPE_CHECKING:
    from robustseg.bench.config import BenchConfig
    from robustseg.rundir.results import BenchResults

_QUICK_HELP = (
    "A real, small run: 48 px, 64/32 images, 2 epochs; PGD-3 at eps 0, 0.01, 0.03 unless "
    "the config names its own attacks / eps."
)

ConfigArgument = Annotated[
    Path | None, typer.Argument(help="TOML bench config (docs/bench.md). Defaults apply without.")
]
OutOption = Annotated[Path | None, typer.Option(help="Output directory (reports and cache).")]
DatasetOption = Annotated[str | None, typer.Option(help="DATASETS name.")]
ModelsOption = Annotated[str | None, typer.Option(help="Comma-separated MODELS names.")]
BenchModelArgOption = Annotated[
    list[str] | None,
    typer.Option(
        "--model-arg",
        help="Argument key=value set on every model entry of the grid, e.g. "
        "pretrained=DIR (repeatable).",
    ),
]
DefensesOption = Annotated[str | None, typer.Option(help="Comma-separated DEFENSES names.")]
AttacksOption = Annotated[str | None, typer.Option(help="Comma-separated ATTACKS names.")]
EpsOption = Annotated[str | None, typer.Option(help="Comma-separated eps in pixel space [0, 1].")]
PatchAreasOption = Annotated[
    str | None,
    typer.Option(help="Comma-separated patch areas in (0, 1): the columns of every patch attack."),
]
CorruptionsOption = Annotated[
    str | None,
    typer.Option(
        help="Comma-separated CORRUPTIONS names ('common': the 15 of the -C benchmarks, "
        "'robot': the robot:* ones), each evaluated at every --severities."
    ),
]
SeveritiesOption = Annotated[
    str | None, typer.Option(help="Comma-separated corruption severities in 1..5 (default all).")
]
EpochsOption = Annotated[int | None, typer.Option(help="Training epochs.")]
DeviceOption = Annotated[str | None, typer.Option(help="auto, cpu, cuda, cuda:N.")]
SeedOption = Annotated[int | None, typer.Option(help="Seed of data, training and attacks.")]
QuickOption = Annotated[bool, typer.Option("--quick", help=_QUICK_HELP)]
OverwriteOption = Annotated[
    bool, typer.Option("--overwrite", help="Replace reports of a different config in --out.")
]
WorkersOption = Annotated[
    int,
    typer.Option(
        help="Local worker processes sharing --out (trainings and cells claimed atomically); "
        "reports are written when all are done."
    ),
]
ShardOption = Annotated[
    str | None,
    typer.Option(
        help="INDEX/COUNT: compute only trainings k with k % COUNT == INDEX and their cells "
        "(one per machine / SLURM array task), then run --merge.",
    ),
]
StrongOption = Annotated[
    bool | None,
    typer.Option(
        "--strong",
        help="Also attack every training with sea (and, with adv-lib installed and >= 3 "
        "classes, the advlib:* entries), so the worst-case row is the robust mIoU; runs the "
        "gradient-masking diagnostics too.",
        show_default=False,
    ),
]
StrongStepsOption = Annotated[
    int | None, typer.Option(help="Iterations of each of SEA's runs under --strong.")
]
DiagnosticsOption = Annotated[
    bool | None,
    typer.Option(
        "--diagnostics/--no-diagnostics",
        help="Run the gradient-masking diagnostics (default: with --strong).",
        show_default=False,
    ),
]
MergeOption = Annotated[
    bool,
    typer.Option("--merge", help="Only assemble the reports from the cache (after --shard runs)."),
]


def bench(
    config: ConfigArgument = None,
    out: OutOption = None,
    dataset: DatasetOption = None,
    data_root: DataRootOption = None,
    models: ModelsOption = None,
    model_arg: BenchModelArgOption = None,
    defenses: DefensesOption = None,
    attacks: AttacksOption = None,
    eps: EpsOption = None,
    patch_areas: PatchAreasOption = None,
    corruptions: CorruptionsOption = None,
    severities: SeveritiesOption = None,
    epochs: EpochsOption = None,
    image_size: ImageSizeOption = None,
    device: DeviceOption = None,
    seed: SeedOption = None,
    strong: StrongOption = None,
    strong_steps: StrongStepsOption = None,
    diagnostics: DiagnosticsOption = None,
    max_memory: MaxMemoryOption = None,
    quick: QuickOption = False,
    overwrite: OverwriteOption = False,
    no_progress: NoProgressOption = False,
    workers: WorkersOption = 1,
    shard: ShardOption = None,
    merge: MergeOption = False,
) -> None:
    """Train each defense, attack it at every eps, and report the mIoU matrix."""
    flags: dict[str, Any] = {
        "out": out,
        "dataset": dataset,
        "data_root": data_root,
        "models": models,
        "defenses": defenses,
        "attacks": attacks,
        "eps": parse_eps(eps) if eps is not None else None,
        "patch_areas": patch_areas,
        "corruptions": corruptions,
        "severities": severities,
        "epochs": epochs,
        "image_size": parse_image_size(image_size),
        "device": device,
        "seed": seed,
        "strong": strong,
        "strong_steps": strong_steps,
        "diagnostics": diagnostics,
        "max_memory": max_memory,
    }
    given = {key: value for key, value in flags.items() if value is not None}
    settings = bench_settings(config, given, quick=quick, model_args=model_arg)
    _run(
        settings,
        workers=workers,
        shard=shard,
        merge=merge,
        overwrite=overwrite,
        progress=not no_progress,
    )


def bench_settings(
    config: Path | None,
    flags: dict[str, Any],
    *,
    quick: bool,
    model_args: list[str] | None = None,
) -> BenchConfig:
    """The run's config: the file (or the defaults), ``--quick``, then the flags on top.

    ``--quick`` keeps the attacks and eps a file names (and says so), see
    :func:`~robustseg.bench.quick.quick_config`. ``model_args`` (``--model-arg key=value``
    items) are set on every model entry, over the entry's own arguments.

    Raises:
        ConfigError: a bad file, key or value.
    """
    from robustseg.bench.config import BenchConfig, from_mapping
    from robustseg.bench.config_file import load_config
    from robustseg.bench.quick import quick_config, quick_keeps

    base = load_config(config) if config is not None else None
    if quick:
        kept = quick_keeps(base) if base is not None else []
        if kept and config is not None:
            typer.echo(f"--quick: a small run, with the {' and '.join(kept)} of {config.name}")
        base = quick_config(base)
    settings = from_mapping(flags, base=base or BenchConfig())
    extra = parse_assignments(model_args, option="--model-arg")
    if not extra:
        return settings
    models = tuple(replace(model, args={**model.args, **extra}) for model in settings.models)
    return replace(settings, models=models)


def _run(
    settings: BenchConfig,
    *,
    workers: int,
    shard: str | None,
    merge: bool,
    overwrite: bool,
    progress: bool,
) -> None:
    if merge and (shard is not None or workers != 1):
        raise ConfigError("Expected --merge alone, without --shard or --workers")
    from robustseg.bench.runner import run_bench
    from robustseg.bench.workers import parse_shard, run_worker, run_workers
    from robustseg.engine import distributed

    shard_of = parse_shard(shard)
    if workers != 1:
        run_workers(settings, workers, shard=shard_of)
    elif shard_of is not None:
        run_worker(settings, shard=shard_of, progress=progress)
    if shard_of is not None:
        if distributed.is_main():
            typer.echo(
                f"Shard {shard_of[0]}/{shard_of[1]} done in {settings.out}/cache; when every "
                "shard is done, write the reports with: robustseg bench ... --merge"
            )
        return
    results = run_bench(settings, overwrite=overwrite, progress=progress, merge=merge)
    if distributed.is_main():
        _publish(settings, results)


def _publish(settings: BenchConfig, results: BenchResults) -> None:
    """Write the reports (unless current) and print the matrices."""
    from robustseg.report import print_results, publish_report

    publish_report(results, settings.out)
    print_results(
        results,
        hint=f"A large grid: this is its summary. `robustseg show {settings.out} --all` prints "
        "every table; `--model`, `--defense`, `--attack` print a part.",
    )
    if results.missing:
        typer.echo(f"Missing (not cached): {len(results.missing)} cells, e.g. {results.missing[0]}")
    typer.echo(
        f"Reports in {settings.out}/ (report.html, results.json, matrix.md, matrix.csv, "
        "heatmap.png, curves.png)"
    )


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("bench")(bench)
