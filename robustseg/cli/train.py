"""``robustseg train``: train a model with a defense; checkpoints resume automatically."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from robustseg.cli._options import parse_assignments, parse_image_size
from robustseg.errors import ConfigError

__all__ = ["register", "train_command"]


def _default_val_split(dataset: str, requested: str) -> str | None:
    from robustseg.registry import DATASETS

    if requested.lower() == "none":
        return None
    if requested != "auto":
        return requested
    splits = getattr(DATASETS.get(dataset), "splits", ())
    return "val" if "val" in splits else None


def train_command(
    out: Annotated[Path, typer.Option("--out", help="Output folder (checkpoints, metrics).")],
    dataset: Annotated[str, typer.Option(help="DATASETS name.")] = "synthetic-indoor",
    data_root: Annotated[str | None, typer.Option(help="Dataset root directory.")] = None,
    dataset_arg: Annotated[
        list[str] | None, typer.Option("--dataset-arg", help="Dataset argument key=value.")
    ] = None,
    image_size: Annotated[
        str | None, typer.Option(help="Resize images to SIDE or HxW (e.g. 64, 48x64).")
    ] = None,
    train_split: Annotated[str, typer.Option(help="Training split.")] = "train",
    val_split: Annotated[
        str, typer.Option(help="Validation split for early stopping; 'auto' or 'none'.")
    ] = "auto",
    model: Annotated[str, typer.Option(help="MODELS name.")] = "segformer",
    model_arg: Annotated[
        list[str] | None,
        typer.Option("--model-arg", help="Model argument key=value, e.g. variant=b0."),
    ] = None,
    defense: Annotated[str, typer.Option(help="DEFENSES name.")] = "none",
    defense_arg: Annotated[
        list[str] | None,
        typer.Option("--defense-arg", help="Defense argument key=value, e.g. lam=1."),
    ] = None,
    attack: Annotated[
        str | None, typer.Option(help="Training attack (ATTACKS name); default PGD eps 0.01.")
    ] = None,
    attack_arg: Annotated[
        list[str] | None,
        typer.Option("--attack-arg", help="Training attack argument key=value, e.g. steps=5."),
    ] = None,
    epochs: Annotated[int, typer.Option(help="Epochs (upper bound with early stopping).")] = 50,
    batch_size: Annotated[int, typer.Option(help="Images per step.")] = 16,
    lr: Annotated[float, typer.Option(help="SGD learning rate (poly schedule).")] = 0.01,
    momentum: Annotated[float, typer.Option(help="SGD momentum.")] = 0.9,
    weight_decay: Annotated[float, typer.Option(help="SGD weight decay.")] = 5e-4,
    patience: Annotated[int, typer.Option(help="Early-stopping patience in epochs (0: off).")] = 10,
    steps_per_epoch: Annotated[
        int | None, typer.Option(help="At most this many steps per epoch.")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of initialisation, data order, attacks.")] = 0,
    device: Annotated[str, typer.Option(help="auto, cpu, cuda, cuda:N.")] = "auto",
    amp: Annotated[bool, typer.Option("--amp/--no-amp", help="Mixed precision.")] = False,
    channels_last: Annotated[
        bool, typer.Option("--channels-last", help="Channels-last memory format.")
    ] = False,
    num_workers: Annotated[int, typer.Option(help="DataLoader workers.")] = 0,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="No progress bars.")] = False,
) -> None:
    """Train a model with a defense; rerunning the same command resumes where it stopped."""
    from robustseg.engine import TrainConfig, build_model, distributed, train
    from robustseg.registry import DATASETS, DEFENSES

    console = Console(quiet=not distributed.is_main())  # under torchrun rank 0 reports
    data_kwargs = parse_assignments(dataset_arg, option="--dataset-arg")
    if image_size is not None:
        data_kwargs["image_size"] = parse_image_size(image_size)
    if data_root is not None:
        data_kwargs["root"] = data_root
    train_set = DATASETS.create(dataset, split=train_split, **data_kwargs)
    val_name = _default_val_split(dataset, val_split)
    val_kwargs = {**data_kwargs, **({"augment": False} if "augment" in data_kwargs else {})}
    val_set = DATASETS.create(dataset, split=val_name, **val_kwargs) if val_name else None

    model_kwargs = parse_assignments(model_arg, option="--model-arg")
    model_kwargs.setdefault("num_classes", train_set.num_classes)
    net = build_model(model, seed=seed, **model_kwargs)

    defense_kwargs = parse_assignments(defense_arg, option="--defense-arg")
    attack_kwargs = parse_assignments(attack_arg, option="--attack-arg")
    if attack is not None or attack_kwargs:
        if "attack" in defense_kwargs:
            raise ConfigError("Give the training attack either with --attack or --defense-arg")
        defense_kwargs["attack"] = {"name": attack or "pgd", **attack_kwargs}
    objective = DEFENSES.create(defense, **defense_kwargs)

    config = TrainConfig(
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        momentum=momentum,
        weight_decay=weight_decay,
        patience=patience or None,
        steps_per_epoch=steps_per_epoch,
        seed=seed,
        device=device,
        amp=amp,
        channels_last=channels_last,
        num_workers=num_workers,
        progress=not no_progress,
    )
    console.print(
        f"[bold]train[/bold] {model} {model_kwargs} / {defense} on {dataset} "
        f"({train_split}: {len(train_set)} images"
        + (f", {val_name}: {len(val_set)}" if val_set is not None else ", no validation")
        + f") -> {out}"
    )
    result = train(
        net,
        objective,
        train_set,
        val_set=val_set,
        config=config,
        out_dir=out,
        metadata={
            "cli": {
                "dataset": dataset,
                "dataset_kwargs": data_kwargs,
                "train_split": train_split,
                "val_split": val_name,
            }
        },
    )
    table = Table(title="training", title_justify="left", show_edge=False)
    for column in ("epoch", "loss", "terms", "val mIoU", "seconds"):
        table.add_column(column, justify="right" if column != "terms" else "left")
    for record in result.history:
        terms = dict(record.get("train", {}))
        total = terms.pop("total", float("nan"))
        shown = " ".join(f"{k} {v:.3f}" for k, v in terms.items() if "/" not in k)
        val = record.get("val_miou")
        seconds = record.get("seconds")
        table.add_row(
            str(record["epoch"]),
            f"{total:.4f}" if isinstance(total, float) else "-",
            shown,
            f"{val:.4f}" if isinstance(val, float) else "-",
            f"{seconds:.1f}" if isinstance(seconds, float) else "-",
        )
    console.print(table)
    if result.resumed_from:
        console.print(f"resumed after epoch {result.resumed_from}; ran {result.epochs_run} more")
    if result.stopped_early:
        console.print(f"stopped early after epoch {result.epochs_completed}")
    best = f"{result.best_metric:.4f}" if result.best_metric is not None else "n/a"
    console.print(
        f"best epoch {result.best_epoch} (val mIoU {best}): {result.best_checkpoint}\n"
        f"last: {result.last_checkpoint}  metrics: {out / 'metrics.jsonl'}"
    )


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("train")(train_command)
