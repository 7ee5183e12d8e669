"""``robustseg attack``: attack a model on a dataset split and show what the attack does.

For the first ``--num-images`` items of the split it writes adversarial images, amplified
perturbations, panels and ``summary.json`` under ``--out`` (see
:mod:`robustseg.inspection.attack_run`) and prints the scores as a table. A fitted attack
(``patch``, ``universal``) is first fitted on ``--fit-images`` items of ``--fit-split``, or
loaded with ``--fitted`` (see :mod:`robustseg.cli._attack_fitted`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from robustseg.cli import _options as opt
from robustseg.cli.eval import (
    MaxMemoryOption,
    SlidingWindowOption,
    inference_settings,
    windowed,
)
from robustseg.errors import ConfigError

__all__ = ["attack_command", "register"]

_EpsOption = Annotated[
    float | None,
    typer.Option(help="Radius in pixel space [0, 1] (default 0.01; a --fitted state's own)."),
]
_FittedOption = Annotated[
    Path | None,
    typer.Option(
        "--fitted",
        help="A fitted attack's saved state (OUT/fitted/NAME.safetensors of an earlier run): "
        "apply it instead of fitting again.",
    ),
]
_FitSplitOption = Annotated[
    str, typer.Option(help="Split a fitted attack (patch, universal) is fitted on.")
]
_FitImagesOption = Annotated[
    int, typer.Option(help="Fit a fitted attack on the first N items of --fit-split.")
]
_FRESH_HINT = "use a checkpoint trained on this dataset, or pass --model-arg num_classes=..."


def _fmt(value: float | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.4f}"


def _model_and_data(
    checkpoint: Path | None,
    fresh: tuple[str, list[str] | None, int],
    *,
    split: str,
    dataset: str | None,
    overrides: dict[str, Any],
) -> tuple[Any, dict[str, Any], Any]:
    """``(model, how it was made, data)``: a checkpoint's model, or a fresh ``(model,
    --model-arg, seed)`` one for the data's classes; data as trained unless told otherwise."""
    from robustseg.datasets.checkpoint_data import checkpoint_data
    from robustseg.engine import build_model, load_model

    name, model_arg, seed = fresh
    net: Any = None
    metadata: dict[str, Any] = {}
    info: dict[str, Any] = {}
    if checkpoint is not None:
        if model_arg:
            raise ConfigError(
                "Expected `--model-arg` only for a fresh --model, but got it with --checkpoint",
                hint="the checkpoint rebuilds the model it was trained with",
            )
        net, metadata = load_model(checkpoint)
        info = {"checkpoint": str(checkpoint), "spec": metadata.get("model")}
    data = checkpoint_data(
        metadata, split=split, dataset=dataset, overrides=overrides, default="synthetic-indoor"
    )
    if net is None:
        kwargs = opt.model_args(model_arg, data.dataset.num_classes)
        net = build_model(name, seed=seed, **kwargs)
        info = {"fresh": {"name": name, "kwargs": kwargs, "seed": seed}}
    data.check_model(net, hint=_FRESH_HINT)
    return net, info, data


def attack_command(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")],
    checkpoint: opt.CheckpointOption = None,
    model: opt.FreshModelOption = "segformer",
    model_arg: opt.ModelArgOption = None,
    dataset: opt.CheckpointDatasetOption = None,
    split: opt.SplitOption = "test",
    data_root: opt.DataRootOption = None,
    dataset_arg: opt.DatasetArgOption = None,
    image_size: opt.ImageSizeOption = None,
    attack: Annotated[str, typer.Option(help="ATTACKS name, e.g. pgd, segpgd, ta:PGD.")] = "pgd",
    attack_arg: opt.AttackArgOption = None,
    eps: _EpsOption = None,
    steps: opt.StepsOption = None,
    target: opt.TargetOption = None,
    num_images: Annotated[int, typer.Option(help="Attack the first N items of the split.")] = 8,
    batch_size: Annotated[int, typer.Option(help="Images per attack batch.")] = 4,
    seed: Annotated[int, typer.Option(help="Seed of the attack (and of a fresh model).")] = 0,
    device: opt.DeviceOption = "auto",
    no_progress: opt.NoProgressOption = False,
    sliding_window: SlidingWindowOption = None,
    max_memory: MaxMemoryOption = None,
    fitted: _FittedOption = None,
    fit_split: _FitSplitOption = "train",
    fit_images: _FitImagesOption = 64,
) -> None:
    """Attack a model on a dataset split; write adversarial images, perturbations, panels
    and a metrics summary. A patch or universal perturbation is fitted on --fit-split first
    (or loaded with --fitted) and saved under OUT/fitted."""
    from robustseg.attacks.for_dataset import check_attack_name
    from robustseg.inspection.attack_run import run_attack

    opt.check_count(num_images, "--num-images")
    opt.check_count(batch_size, "--batch-size")
    opt.check_count(fit_images, "--fit-images")
    check_attack_name(attack)  # before loading anything
    attack_args = opt.parse_attack_args(attack_arg)
    budget, window = inference_settings(max_memory, sliding_window)
    overrides = opt.dataset_overrides(dataset_arg, image_size, data_root)
    net, model_info, data = _model_and_data(
        checkpoint, (model, model_arg, seed), split=split, dataset=dataset, overrides=overrides
    )
    net = windowed(net, window, data.dataset)
    adversary = _adversary(
        attack, data, fitted, attack_args=attack_args,
        eps=eps, seed=seed, steps=steps, target=target,
    )  # fmt: skip
    fit = _fit_first(adversary, net, data, (fit_split, fit_images, batch_size), device, out)
    run = run_attack(
        net, data.dataset, adversary, num_images=num_images, batch_size=batch_size,
        device=device, progress=not no_progress, max_memory=budget,
    )  # fmt: skip
    about = {"model": model_info, "dataset": data.describe(), **_fit_record(adversary, fit)}
    summary = run.write(out, about=about)
    _print_table(Console(), *run.scores(), title=f"{attack} on {len(run.per_image)} images")
    _print_fit(Console(), adversary, about.get("fit"))
    Console().print(
        f"wrote {len(run.per_image)} images, perturbations and panels to {out} "
        f"({run.seconds:.1f} s); scores: {summary}"
    )


def _fit_first(
    adversary: Any, net: Any, data: Any, fitting: tuple[str, int, int], device: str, out: Path
) -> dict[str, Any] | None:
    """For a fitted attack: fit it on ``(split, images, batch size)`` of the data (unless
    it was loaded) and save it under ``out``; what to record. ``None`` for other attacks."""
    from robustseg.attacks.fitted import FittedAttack
    from robustseg.cli._attack_fitted import ready_fitted
    from robustseg.engine import resolve_device
    from robustseg.registry import DATASETS

    if not isinstance(adversary, FittedAttack):
        return None
    split, images, batch_size = fitting
    fit_data = DATASETS.create(data.name, split=split, **data.kwargs)
    return ready_fitted(
        adversary, net, fit_data, fit_images=images, batch_size=batch_size,
        device=resolve_device(device), out=out,
    )  # fmt: skip


def _fit_record(adversary: Any, fit: dict[str, Any] | None) -> dict[str, Any]:
    """``{"fit": ...}`` for summary.json after the run (with what a patch covered), or ``{}``."""
    from robustseg.cli._attack_fitted import applied_summary

    return {} if fit is None else {"fit": {**fit, **applied_summary(adversary)}}


#: ``--eps`` when neither it nor ``--fitted`` is given.
_DEFAULT_EPS = 0.01


def _adversary(
    attack: str,
    data: Any,
    fitted: Path | None,
    *,
    attack_args: dict[str, Any],
    **settings: Any,
) -> Any:
    """The attack to run: created for the data, or a fitted one loaded from ``fitted``."""
    from robustseg.attacks.for_dataset import attack_for
    from robustseg.attacks.traits import is_fitted, threat_family
    from robustseg.cli._attack_fitted import load_saved

    if fitted is None:
        eps = settings.pop("eps")
        eps = _DEFAULT_EPS if eps is None else eps
        return attack_for(attack, data.dataset, args=attack_args, eps=eps, **settings)
    if not is_fitted(attack):
        raise ConfigError(
            f"Expected --fitted only with a fitted attack (threat family universal or patch), "
            f"but --attack is '{attack}' (family {threat_family(attack)})"
        )
    if attack_args or settings.get("target") is not None:
        raise ConfigError(
            "Expected no --attack-arg / --target with --fitted: the saved state was fitted "
            "with its own arguments (its .json sidecar lists them)"
        )
    loaded = load_saved(fitted, attack)
    eps = settings.get("eps")
    if eps is not None and eps != getattr(loaded, "eps", None):
        raise ConfigError(
            f"Expected no --eps with --fitted other than the state's own "
            f"({getattr(loaded, 'eps', None)}), but got --eps {eps:g}: the state was fitted "
            "at its eps and runs at it",
            hint="leave out --eps, or fit again at the new eps (without --fitted)",
        )
    return loaded


def _print_fit(console: Console, adversary: Any, fit: dict[str, Any] | None) -> None:
    """Where the fitted state went and, for a patch, what its area came to (if fitted)."""
    if fit is None:
        return
    console.print(
        f"fitted state: {fit['state']}" + (f", image: {fit['image']}" if "image" in fit else "")
    )
    if "mean_coverage" in fit:
        asked = f"area {adversary.area:g}" if adversary.area else f"side {adversary.patch_size} px"
        console.print(
            f"patch ({asked}) covered {fit['mean_coverage']:.2%} of an image on average "
            "(perspective, scale and clipping to the free space); images left clean for want "
            f"of free space: {fit['skipped']}"
        )


def _print_table(console: Console, clean: Any, adv: Any, *, title: str) -> None:
    table = Table(title=title, title_justify="left", show_edge=False)
    for column in ("metric", "clean", "adversarial", "change"):
        table.add_column(column, justify="left" if column == "metric" else "right")

    def row(label: str, a: float | None, b: float | None) -> None:
        change = None if a is None or b is None else b - a
        table.add_row(label, _fmt(a), _fmt(b), _fmt(change))

    row("mIoU", clean.miou, adv.miou)
    row("pixel accuracy", clean.pixel_accuracy, adv.pixel_accuracy)
    if clean.obstacle_as_free is not None:
        row("obstacle predicted free", clean.obstacle_as_free, adv.obstacle_as_free)
        row("free predicted obstacle", clean.free_as_obstacle, adv.free_as_obstacle)
    for name, value in clean.per_class_iou.items():
        row(f"IoU {name}", value, adv.per_class_iou.get(name))
    console.print(table)


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("attack")(attack_command)
