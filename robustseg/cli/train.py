"""``robustseg train``: train a model with a defense; checkpoints resume automatically."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from robustseg.cli import _options as opt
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


_Out = Annotated[Path, typer.Option("--out", help="Output folder (checkpoints, metrics).")]
_ValSplit = Annotated[
    str, typer.Option(help="Validation split for early stopping; 'auto' or 'none'.")
]
_ValFraction = Annotated[
    float,
    typer.Option(
        help="With --val-split auto and a dataset without a val split: the share of the "
        "training split held out for validation (by scene); 0: none."
    ),
]
_ModelArg = Annotated[
    list[str] | None,
    typer.Option("--model-arg", help="Model argument key=value, e.g. variant=b0."),
]
_DefenseArg = Annotated[
    list[str] | None,
    typer.Option("--defense-arg", help="Defense argument key=value, e.g. lam=1."),
]
_Attack = Annotated[
    str | None, typer.Option(help="Training attack (ATTACKS name); default PGD eps 0.01.")
]
_AttackArg = Annotated[
    list[str] | None,
    typer.Option("--attack-arg", help="Training attack argument key=value, e.g. steps=5."),
]
_Epochs = Annotated[int, typer.Option(help="Epochs (upper bound with early stopping).")]
_Patience = Annotated[int, typer.Option(help="Early-stopping patience in epochs (0: off).")]
_StepsPerEpoch = Annotated[int | None, typer.Option(help="At most this many steps per epoch.")]
_Seed = Annotated[int, typer.Option(help="Seed of initialisation, data order, attacks.")]
_Amp = Annotated[bool, typer.Option("--amp/--no-amp", help="Mixed precision.")]
_ChannelsLast = Annotated[
    bool, typer.Option("--channels-last", help="Channels-last memory format.")
]
_Optimizer = Annotated[
    str, typer.Option(help="sgd (momentum, L2 weight decay) or adamw (decoupled weight decay).")
]
_Schedule = Annotated[
    str, typer.Option(help="Learning rate over the steps: poly, cosine or constant.")
]
_Freeze = Annotated[
    list[str] | None,
    typer.Option(
        "--freeze",
        help="Keep these layers fixed while fine-tuning: layer aliases or module paths, "
        "repeated or comma-separated (e.g. encoder.stage1,encoder.stage2).",
    ),
]


def train_command(
    out: _Out,
    dataset: Annotated[str, typer.Option(help="DATASETS name.")] = "synthetic-indoor",
    data_root: opt.DataRootOption = None,
    dataset_arg: opt.DatasetArgOption = None,
    image_size: opt.ImageSizeOption = None,
    train_split: Annotated[str, typer.Option(help="Training split.")] = "train",
    val_split: _ValSplit = "auto",
    val_fraction: _ValFraction = 0.1,
    model: Annotated[str, typer.Option(help="MODELS name.")] = "segformer",
    model_arg: _ModelArg = None,
    defense: Annotated[str, typer.Option(help="DEFENSES name.")] = "none",
    defense_arg: _DefenseArg = None,
    attack: _Attack = None,
    attack_arg: _AttackArg = None,
    epochs: _Epochs = 50,
    batch_size: Annotated[int, typer.Option(help="Images per step.")] = 16,
    optimizer: _Optimizer = "sgd",
    lr: Annotated[float, typer.Option(help="Initial learning rate.")] = 0.01,
    momentum: Annotated[float, typer.Option(help="SGD momentum.")] = 0.9,
    weight_decay: Annotated[float, typer.Option(help="Weight decay.")] = 5e-4,
    schedule: _Schedule = "poly",
    freeze: _Freeze = None,
    patience: _Patience = 10,
    steps_per_epoch: _StepsPerEpoch = None,
    seed: _Seed = 0,
    device: opt.DeviceOption = "auto",
    amp: _Amp = False,
    channels_last: _ChannelsLast = False,
    num_workers: Annotated[int, typer.Option(help="DataLoader workers.")] = 0,
    no_progress: opt.NoProgressOption = False,
) -> None:
    """Train a model with a defense; rerunning the same command resumes where it stopped."""
    from robustseg.engine import TrainConfig

    data_kwargs = opt.dataset_overrides(dataset_arg, image_size, data_root)
    train_set, val_set = _datasets(
        dataset, data_kwargs, (train_split, val_split), val_fraction=val_fraction, seed=seed
    )
    net, model_kwargs = _model(model, model_arg, train_set.num_classes, seed=seed)
    objective = _objective(defense, defense_arg, attack, attack_arg)
    config = TrainConfig(
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        momentum=momentum,
        weight_decay=weight_decay,
        **_tuning(optimizer, schedule, freeze),
        patience=patience or None,
        steps_per_epoch=steps_per_epoch,
        seed=seed,
        device=device,
        amp=amp,
        channels_last=channels_last,
        num_workers=num_workers,
        progress=not no_progress,
    )
    title = f"{model} {model_kwargs} / {defense} on {dataset}"
    _run(title, (net, objective, train_set, val_set), config, out, (dataset, data_kwargs))


def _model(
    name: str, model_arg: list[str] | None, num_classes: int, *, seed: int
) -> tuple[Any, dict[str, Any]]:
    """The model of ``--model`` / ``--model-arg`` (``num_classes`` the dataset's by default),
    and its arguments."""
    from robustseg.engine import build_model

    kwargs = opt.model_args(model_arg, num_classes)
    return build_model(name, seed=seed, **kwargs), kwargs


def _tuning(optimizer: str, schedule: str, freeze: list[str] | None) -> dict[str, Any]:
    """The TrainConfig fields of ``--optimizer``, ``--schedule`` and ``--freeze`` (each
    ``--freeze`` may list several names, comma-separated)."""
    names = [n.strip() for value in freeze or () for n in value.split(",") if n.strip()]
    return {"optimizer": optimizer, "schedule": schedule, "freeze": tuple(names)}


def _datasets(
    dataset: str,
    kwargs: dict[str, Any],
    splits: tuple[str, str],
    *,
    val_fraction: float,
    seed: int,
) -> tuple[Any, Any]:
    """The training split and the validation split (``None`` without one): the dataset's
    own, else (``auto``) ``val_fraction`` of the training split held out by scene.

    ``--val-fraction`` is checked even where the dataset's own split makes it unused.
    """
    from robustseg.datasets.val_split import carve_validation
    from robustseg.registry import DATASETS

    if not 0 <= val_fraction < 1:  # NaN too
        raise ConfigError(
            f"Expected `--val-fraction` to be a float in [0, 1), but got {val_fraction}",
            hint="the share of the training split held out for validation, e.g. 0.1",
        )
    train_split, val_split = splits
    train_set = DATASETS.create(dataset, split=train_split, **kwargs)
    plain_kwargs = {**kwargs, **({"augment": False} if "augment" in kwargs else {})}
    val_name = _default_val_split(dataset, val_split)
    if val_name is not None:
        return train_set, DATASETS.create(dataset, split=val_name, **plain_kwargs)
    if val_split != "auto" or not val_fraction:
        return train_set, None
    plain = DATASETS.create(dataset, split=train_split, **plain_kwargs)
    return carve_validation(train_set, fraction=val_fraction, seed=seed, val_source=plain)


def _objective(
    defense: str, defense_arg: list[str] | None, attack: str | None, attack_arg: list[str] | None
) -> Any:
    """The defense, with the training attack of ``--attack`` / ``--attack-arg`` if given."""
    from robustseg.defenses.base import DEFAULT_TRAINING_ATTACK
    from robustseg.registry import DEFENSES

    defense_kwargs = opt.parse_assignments(defense_arg, option="--defense-arg")
    attack_kwargs = opt.parse_assignments(attack_arg, option="--attack-arg")
    if attack is not None or attack_kwargs:
        if not getattr(DEFENSES.get(defense), "uses_attack", True):  # it would be ignored
            raise ConfigError(
                f"Expected --attack / --attack-arg only with a defense that trains on "
                f"adversarial images, but --defense '{defense}' uses no attack",
                hint="choose a defense such as at, mixed-at or hidden-at, or leave out --attack",
            )
        if "attack" in defense_kwargs:
            raise ConfigError("Give the training attack either with --attack or --defense-arg")
        name = attack or DEFAULT_TRAINING_ATTACK["name"]
        defense_kwargs["attack"] = {"name": name, **attack_kwargs}
    return DEFENSES.create(defense, **defense_kwargs)


def _run(
    title: str,
    parts: tuple[Any, Any, Any, Any],
    config: Any,
    out: Path,
    data: tuple[str, dict[str, Any]],
) -> None:
    """Train (``parts``: model, defense, training and validation split) and report."""
    from robustseg.datasets.checkpoint_data import training_data_metadata
    from robustseg.engine import distributed, train

    console = Console(quiet=not distributed.is_main())  # under torchrun rank 0 reports
    net, objective, train_set, val_set = parts
    split = f"{train_set.split}: {len(train_set)} images"
    val = f", {val_set.split}: {len(val_set)}" if val_set is not None else ", no validation"
    console.print(f"[bold]train[/bold] {title} ({split}{val}) -> {out}")
    metadata = training_data_metadata(
        data[0],
        data[1],
        train_split=train_set.split,
        val_split=val_set.split if val_set is not None else None,
    )
    result = train(
        net, objective, train_set, val_set=val_set, config=config, out_dir=out, metadata=metadata
    )
    _print_result(console, result, out)


def _print_result(console: Console, result: Any, out: Path) -> None:
    """The per-epoch table, and where the checkpoints are."""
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
