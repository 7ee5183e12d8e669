"""``robustseg certify``: certify a model on a dataset split with randomized smoothing.

A checkpoint (``--checkpoint``) or a fresh model entry (``--model``, ``--model-arg``) is
certified by ``segcertify`` on the first ``--num-images`` items of the split at every
``--radius``; the certified scores per radius are printed and written to
``OUT/summary.json``, and with ``--image`` one panel per image (certified free space,
certified obstacle and abstained pixels over the image) to ``OUT/panels``
(:mod:`robustseg.inspection.certify_run`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from robustseg.cli import _options as opt
from robustseg.cli.attack import _model_and_data
from robustseg.cli.eval import MaxMemoryOption, inference_settings
from robustseg.errors import ConfigError, RobustSegError

__all__ = ["certify_command", "register"]

#: The radii when no ``--radius`` is given.
DEFAULT_RADII = (0.0, 0.12, 0.25, 0.5)
_KEYS = ("sigma", "n0", "n", "alpha", "correction", "radius", "batch_size")


def _fmt(value: float | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.4f}"


def _as_options(exc: RobustSegError) -> RobustSegError:
    """The error with each argument named as its option (``sigma`` -> ``--sigma``)."""
    message = exc.message.replace("Unknown correction", "Unknown `--correction`")
    for key in _KEYS:
        message = message.replace(f"argument `{key}`", f"`--{key.replace('_', '-')}`")
        message = message.replace(f"`{key}`", f"`--{key.replace('_', '-')}`")
    return type(exc)(message, hint=exc.hint)


def _certifier(settings: dict[str, Any], radii: list[float]) -> Any:
    """The ``segcertify`` certifier of the options, its radii checked.

    Raises:
        ConfigError: a bad value, naming its option.
    """
    from robustseg.certify.base import check_radii
    from robustseg.registry import CERTIFIERS

    try:
        check_radii(radii)
        return CERTIFIERS.create("segcertify", **settings)
    except RobustSegError as exc:
        raise _as_options(exc) from None


_RadiusOption = Annotated[
    list[float] | None,
    typer.Option("--radius", help="L2 radius (pixel space); repeat for several."),
]
_BatchOption = Annotated[
    int | None, typer.Option(help="Noisy samples per forward pass (default 64).")
]
_ImageOption = Annotated[
    bool,
    typer.Option(
        "--image",
        help="Also draw OUT/panels/NNNNN.png: certified free space, certified obstacle "
        "and abstained pixels over each image, per radius.",
    ),
]


def certify_command(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")],
    checkpoint: opt.CheckpointOption = None,
    model: opt.FreshModelOption = "segformer",
    model_arg: opt.ModelArgOption = None,
    dataset: opt.CheckpointDatasetOption = None,
    split: opt.SplitOption = "test",
    data_root: opt.DataRootOption = None,
    dataset_arg: opt.DatasetArgOption = None,
    image_size: opt.ImageSizeOption = None,
    sigma: Annotated[float, typer.Option(help="Noise standard deviation (pixel space).")] = 0.25,
    n0: Annotated[int, typer.Option("--n0", help="Selection samples per image.")] = 100,
    n: Annotated[int, typer.Option("--n", help="Estimation samples per image.")] = 1000,
    alpha: Annotated[float, typer.Option(help="Family-wise error per image.")] = 0.001,
    radius: _RadiusOption = None,
    correction: Annotated[str, typer.Option(help="holm or bonferroni.")] = "holm",
    num_images: Annotated[int, typer.Option(help="Certify the first N items of the split.")] = 8,
    batch_size: _BatchOption = None,
    seed: Annotated[int, typer.Option(help="Seed of the noise (and of a fresh model).")] = 0,
    device: opt.DeviceOption = "auto",
    max_memory: MaxMemoryOption = None,
    image: _ImageOption = False,
) -> None:
    """Certify a model with randomized smoothing (segcertify) on a dataset split; print the
    certified scores per radius and write OUT/summary.json (and panels with --image)."""
    from robustseg.engine import resolve_device
    from robustseg.inspection.certify_run import run_certify, write_summary

    opt.check_count(num_images, "--num-images")
    radii = list(radius) if radius else list(DEFAULT_RADII)
    settings = {"sigma": sigma, "n0": n0, "n": n, "alpha": alpha, "correction": correction}
    certifier = _certifier(settings, radii)  # bad values fail before anything is loaded
    if batch_size is not None:
        opt.check_count(batch_size, "--batch-size")
    budget, _ = inference_settings(max_memory, None)
    overrides = opt.dataset_overrides(dataset_arg, image_size, data_root)
    net, model_info, data = _model_and_data(
        checkpoint, (model, model_arg, seed), split=split, dataset=dataset, overrides=overrides
    )
    dev = resolve_device(device)
    try:
        run = run_certify(
            net.to(dev), data.dataset, certifier, radii=radii, num_images=num_images,
            seed=seed, batch_size=batch_size, max_memory=budget, device=dev, out=out,
            images=image,
        )  # fmt: skip
    except ConfigError as exc:
        raise _as_options(exc) from None
    summary = write_summary(run, out, {"model": model_info, "dataset": data.describe()})
    _print_table(run.scores(), f"segcertify sigma={sigma:g} on {len(run.per_image)} images")
    drawn = f", panels in {out / 'panels'}" if image else ""
    done = f"certified {len(run.per_image)} images ({run.seconds:.1f} s)"
    Console().print(f"{done}: {summary}{drawn}")


def _print_table(scores: list[dict[str, Any]], title: str) -> None:
    table = Table(title=title, title_justify="left", show_edge=False)
    columns = [
        ("radius", "radius"),
        ("certified mIoU", "certified_miou"),
        ("certified acc", "certified_pixel_accuracy"),
        ("abstain", "abstain_rate"),
        ("obstacle→free", "certified_obstacle_as_free"),
        ("free recall", "certified_free_recall"),
        ("smoothed mIoU", "smoothed_miou"),
    ]
    for header, _ in columns:
        table.add_column(header, justify="right")
    for row in scores:
        table.add_row(f"{row['radius']:g}", *[_fmt(row[key]) for _, key in columns[1:]])
    Console().print(table)


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("certify")(certify_command)
