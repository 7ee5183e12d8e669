"""``robustseg bench [CONFIG.toml]``: the eps-by-defense mIoU matrix, cached and resumable."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from robustseg.bench.config import BenchConfig, from_mapping, load_config, quick_config
from robustseg.errors import ConfigError


def bench(
    config: Annotated[
        Path | None,
        typer.Argument(help="TOML bench config (docs/bench.md). Defaults apply without."),
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Output directory (reports and cache).")] = None,
    dataset: Annotated[str | None, typer.Option(help="DATASETS name.")] = None,
    data_root: Annotated[str | None, typer.Option(help="Dataset root directory.")] = None,
    models: Annotated[str | None, typer.Option(help="Comma-separated MODELS names.")] = None,
    defenses: Annotated[str | None, typer.Option(help="Comma-separated DEFENSES names.")] = None,
    attacks: Annotated[str | None, typer.Option(help="Comma-separated ATTACKS names.")] = None,
    eps: Annotated[
        str | None, typer.Option(help="Comma-separated eps in pixel space [0, 1].")
    ] = None,
    epochs: Annotated[int | None, typer.Option(help="Training epochs.")] = None,
    image_size: Annotated[int | None, typer.Option(help="Image side in pixels.")] = None,
    device: Annotated[str | None, typer.Option(help="auto, cpu, cuda, cuda:N.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of data, training and attacks.")] = None,
    quick: Annotated[
        bool,
        typer.Option(
            "--quick", help="A real, small run: 48 px, 2 epochs, PGD-3 (~25 s on 2 CPU cores)."
        ),
    ] = False,
    overwrite: Annotated[
        bool,
        typer.Option("--overwrite", help="Replace reports of a different config in --out."),
    ] = False,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="No progress bars.")] = False,
    workers: Annotated[
        int,
        typer.Option(
            help="Local worker processes sharing --out (trainings and cells claimed "
            "atomically); reports are written when all are done."
        ),
    ] = 1,
    shard: Annotated[
        str | None,
        typer.Option(
            help="INDEX/COUNT: compute only trainings k with k % COUNT == INDEX and their "
            "cells (one per machine / SLURM array task), then run --merge.",
        ),
    ] = None,
    merge: Annotated[
        bool,
        typer.Option(
            "--merge", help="Only assemble the reports from the cache (after --shard runs)."
        ),
    ] = False,
) -> None:
    """Train each defense, attack it at every eps, and report the mIoU matrix."""
    from robustseg.bench.report import print_matrices
    from robustseg.bench.runner import run_bench
    from robustseg.bench.workers import parse_shard, run_worker, run_workers
    from robustseg.engine import distributed

    flags: dict[str, Any] = {
        "out": out,
        "dataset": dataset,
        "data_root": data_root,
        "models": models,
        "defenses": defenses,
        "attacks": attacks,
        "eps": eps,
        "epochs": epochs,
        "image_size": image_size,
        "device": device,
        "seed": seed,
    }
    given = {k: v for k, v in flags.items() if v is not None}
    base = load_config(config) if config is not None else BenchConfig()
    if quick:
        base = quick_config(base if config is not None else None)
    settings = from_mapping(given, base=base)
    shard_of = parse_shard(shard)
    if merge and (shard_of is not None or workers != 1):
        raise ConfigError("Expected --merge alone, without --shard or --workers")
    if workers != 1:
        run_workers(settings, workers, shard=shard_of)
    elif shard_of is not None:
        run_worker(settings, shard=shard_of, progress=not no_progress)
    if shard_of is not None:
        if distributed.is_main():
            typer.echo(
                f"Shard {shard_of[0]}/{shard_of[1]} done in {settings.out}/cache; when every "
                "shard is done, write the reports with: robustseg bench ... --merge"
            )
        return
    results = run_bench(settings, overwrite=overwrite, progress=not no_progress, merge=merge)
    if not distributed.is_main():
        return
    print_matrices(results)
    if results.missing:
        typer.echo(f"Missing (not cached): {len(results.missing)} cells, e.g. {results.missing[0]}")
    typer.echo(
        f"Reports in {settings.out}/ (report.html, results.json, matrix.md, matrix.csv, "
        "heatmap.png, curves.png)"
    )


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("bench")(bench)
