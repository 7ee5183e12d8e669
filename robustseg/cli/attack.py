"""``robustseg attack``: attack a model on a dataset split and show what the attack does.

For the first ``--num-images`` items of the split it writes, under ``--out``::

    adversarial/00000.png    the adversarial image (8-bit PNG, so quantised to 1/255)
    perturbation/00000.png   the perturbation, amplified: 0.5 + delta / (2 max|delta|)
    panels/00000.png         image | ground truth | clean prediction | adversarial prediction,
                             with the per-image mIoU of both predictions
    summary.json             the attack, model, data, clean and adversarial scores
                             (dataset-level mIoU over these images, pixel accuracy, per-class
                             IoU, free-space safety rates) and per-image numbers

and prints the scores as a table.
"""

from __future__ import annotations

import io
import json
import math
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from robustseg._atomic import atomic_write_bytes, atomic_write_text, make_dirs
from robustseg.cli._options import parse_assignments
from robustseg.errors import ConfigError

__all__ = ["attack_command", "register"]

# Mask colours and image conversion are shared with the bench's HTML report
# (robustseg.visualize): obstacle red, free green; ignored pixels are black in these tiles.
_IGNORE_COLOUR = (0, 0, 0)
_TILE_MIN = 160  # tiles are upscaled (nearest) to at least this height, for readable panels
_TITLE_HEIGHT = 16
_STRIP_HEIGHT = 20


def _to_uint8_image(image: Any) -> Any:
    from robustseg.visualize import image_to_uint8

    return image_to_uint8(image)


def _mask_rgb(mask: Any, num_classes: int, ignore_index: int) -> Any:
    from robustseg.visualize import mask_to_rgb

    return mask_to_rgb(mask, num_classes, ignore_index, ignore_colour=_IGNORE_COLOUR)


def _fmt(value: float | None, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}f}"


def _panel(tiles: Sequence[Any], titles: Sequence[str], strip: str) -> Any:
    from PIL import Image, ImageDraw, ImageFont

    height, width = tiles[0].shape[:2]
    scale = max(1, math.ceil(_TILE_MIN / height))
    tile_h, tile_w = height * scale, width * scale
    gap = 4
    canvas = Image.new(
        "RGB",
        (len(tiles) * tile_w + (len(tiles) - 1) * gap, _STRIP_HEIGHT + _TITLE_HEIGHT + tile_h),
        (255, 255, 255),
    )
    draw = ImageDraw.Draw(canvas)
    font = ImageFont.load_default()
    draw.text((4, 4), strip, fill=(0, 0, 0), font=font)
    for i, (tile, title) in enumerate(zip(tiles, titles, strict=True)):
        x = i * (tile_w + gap)
        draw.text((x + 2, _STRIP_HEIGHT + 2), title, fill=(0, 0, 0), font=font)
        image = Image.fromarray(tile).resize((tile_w, tile_h), Image.Resampling.NEAREST)
        canvas.paste(image, (x, _STRIP_HEIGHT + _TITLE_HEIGHT))
    return canvas


def _batches(
    indices: Sequence[int], dataset: Any, batch_size: int
) -> Iterator[tuple[list[int], Any]]:
    """Consecutive items stacked into batches; items of another size start a new batch."""
    import torch

    pending: list[int] = []
    items: list[tuple[Any, Any]] = []
    for index in indices:
        image, mask = dataset[index]
        if items and (image.shape != items[0][0].shape or len(items) == batch_size):
            yield pending, (torch.stack([i for i, _ in items]), torch.stack([m for _, m in items]))
            pending, items = [], []
        pending.append(index)
        items.append((image, mask))
    if items:
        yield pending, (torch.stack([i for i, _ in items]), torch.stack([m for _, m in items]))


def _clean_json(value: Any) -> Any:
    if isinstance(value, float) and (math.isnan(value) or math.isinf(value)):
        return None
    if isinstance(value, dict):
        return {str(k): _clean_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean_json(v) for v in value]
    return value


def _load_model(
    checkpoint: Path | None, model: str, model_kwargs: dict[str, Any], seed: int
) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """The checkpoint's model, its description and its training-run CLI metadata; without a
    checkpoint ``(None, {"fresh": ...}, {})`` (the fresh model needs the dataset first)."""
    if checkpoint is None:
        return None, {"fresh": {"name": model, "kwargs": dict(model_kwargs), "seed": seed}}, {}
    from robustseg.engine.checkpoint import load_model

    net, metadata = load_model(checkpoint)
    info = {"checkpoint": str(checkpoint), "spec": metadata.get("model")}
    return net, info, dict(metadata.get("cli") or {})


def _fresh_model(
    model: str, model_kwargs: dict[str, Any], num_classes: int, seed: int
) -> tuple[Any, dict[str, Any]]:
    from robustseg.engine import build_model

    kwargs = dict(model_kwargs)
    kwargs.setdefault("num_classes", num_classes)
    net = build_model(model, seed=seed, **kwargs)
    return net, {"fresh": {"name": model, "kwargs": kwargs, "seed": seed}}


def _accepts(name: str, argument: str) -> bool:
    """Whether the ATTACKS factory ``name`` takes ``argument`` (or any keyword)."""
    import inspect

    from robustseg.registry import ATTACKS

    try:
        params = inspect.signature(ATTACKS.get(name)).parameters.values()
    except (TypeError, ValueError):
        return True
    return any(p.name == argument or p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


def _check_attack_name(name: str) -> None:
    """Fail early, with the reason for torchattacks classes robustseg does not list."""
    from robustseg.attacks.torchattacks_adapter import UNSUPPORTED, TorchAttack
    from robustseg.registry import ATTACKS

    if name.startswith("ta:") and name[3:] in UNSUPPORTED:
        TorchAttack(name[3:])  # raises the reason
    ATTACKS.entry(name)


def attack_command(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")],
    checkpoint: Annotated[
        Path | None,
        typer.Option(help="Model checkpoint (.safetensors); otherwise a fresh --model."),
    ] = None,
    model: Annotated[str, typer.Option(help="MODELS name of a fresh model.")] = "segformer",
    model_arg: Annotated[
        list[str] | None,
        typer.Option("--model-arg", help="Fresh-model argument key=value, e.g. variant=tiny."),
    ] = None,
    dataset: Annotated[
        str | None,
        typer.Option(
            help="DATASETS name (default: the checkpoint's training data, else synthetic-indoor)."
        ),
    ] = None,
    split: Annotated[str, typer.Option(help="Dataset split.")] = "test",
    data_root: Annotated[str | None, typer.Option(help="Dataset root directory.")] = None,
    dataset_arg: Annotated[
        list[str] | None, typer.Option("--dataset-arg", help="Dataset argument key=value.")
    ] = None,
    image_size: Annotated[int | None, typer.Option(help="Resize images to this side.")] = None,
    attack: Annotated[str, typer.Option(help="ATTACKS name, e.g. pgd, segpgd, ta:PGD.")] = "pgd",
    attack_arg: Annotated[
        list[str] | None,
        typer.Option("--attack-arg", help="Attack argument key=value, e.g. norm=l2."),
    ] = None,
    eps: Annotated[float, typer.Option(help="Radius in pixel space [0, 1].")] = 0.01,
    steps: Annotated[
        int | None, typer.Option(help="Attack iterations (iterative attacks).")
    ] = None,
    target: Annotated[
        str | None,
        typer.Option(help="Targeted goal: obstacle-to-free or free-to-obstacle."),
    ] = None,
    num_images: Annotated[int, typer.Option(help="Attack the first N items of the split.")] = 8,
    batch_size: Annotated[int, typer.Option(help="Images per attack batch.")] = 4,
    seed: Annotated[int, typer.Option(help="Seed of the attack (and of a fresh model).")] = 0,
    device: Annotated[str, typer.Option(help="auto, cpu, cuda, cuda:N.")] = "auto",
    no_progress: Annotated[bool, typer.Option("--no-progress", help="No progress bar.")] = False,
) -> None:
    """Attack a model on a dataset split; write adversarial images, perturbations, panels
    and a metrics summary."""
    import torch

    from robustseg.engine import resolve_device
    from robustseg.metrics import ConfusionMatrix, per_image_miou
    from robustseg.registry import ATTACKS, DATASETS

    if num_images < 1:
        raise ConfigError(f"Expected `--num-images` >= 1, but got {num_images}")
    if batch_size < 1:
        raise ConfigError(f"Expected `--batch-size` >= 1, but got {batch_size}")
    console = Console()
    _check_attack_name(attack)  # before loading anything
    net, model_info, trained = _load_model(
        checkpoint, model, parse_assignments(model_arg, option="--model-arg"), seed
    )
    name = dataset or trained.get("dataset") or "synthetic-indoor"
    data_kwargs: dict[str, Any] = {}
    if name == trained.get("dataset"):  # as trained, unless overridden
        data_kwargs.update(trained.get("dataset_kwargs") or {})
    data_kwargs.pop("augment", None)
    data_kwargs.update(parse_assignments(dataset_arg, option="--dataset-arg"))
    if image_size is not None:
        data_kwargs["image_size"] = image_size
    if data_root is not None:
        data_kwargs["root"] = data_root
    data = DATASETS.create(name, split=split, **data_kwargs)
    if len(data) == 0:
        raise ConfigError(f"Dataset '{name}' split '{split}' is empty")
    num_classes, ignore_index = data.num_classes, getattr(data, "ignore_index", 255)
    free_class = getattr(data, "free_class", None)
    if net is None:
        net, model_info = _fresh_model(model, model_info["fresh"]["kwargs"], num_classes, seed)
    predicted = getattr(net, "num_classes", num_classes)
    if predicted != num_classes:
        raise ConfigError(
            f"The model predicts {predicted} classes, but dataset '{name}' has {num_classes}",
            hint="use a checkpoint trained on this dataset, or pass --model-arg num_classes=...",
        )

    attack_kwargs = parse_assignments(attack_arg, option="--attack-arg")
    attack_kwargs.setdefault("eps", eps)
    for key, value in (("seed", seed), ("ignore_index", ignore_index)):
        if _accepts(attack, key):  # plugin attacks may not take them
            attack_kwargs.setdefault(key, value)
    if steps is not None:
        attack_kwargs["steps"] = steps
    if target is not None:
        attack_kwargs["target"] = target
        if free_class is not None:
            attack_kwargs.setdefault("free_class", free_class)
    adversary = ATTACKS.create(attack, **attack_kwargs)

    run_device = resolve_device(device)
    net = net.to(run_device).eval()
    for folder in ("adversarial", "perturbation", "panels"):
        make_dirs(out / folder)
    indices = list(range(min(num_images, len(data))))
    clean_cm = ConfusionMatrix(num_classes, ignore_index)
    adv_cm = ConfusionMatrix(num_classes, ignore_index)
    per_image: list[dict[str, Any]] = []
    names = list(getattr(data, "class_names", [str(i) for i in range(num_classes)]))
    started = time.perf_counter()
    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        disable=no_progress,
        transient=True,
    )
    with progress:
        task = progress.add_task(f"{attack} eps={adversary.eps:g}", total=len(indices))
        for batch_indices, (images, masks) in _batches(indices, data, batch_size):
            images, masks = images.to(run_device), masks.to(run_device)
            adv = adversary(net, images, masks, sample_ids=batch_indices)
            with torch.no_grad():
                clean_pred = net(images).argmax(dim=1)
                adv_pred = net(adv).argmax(dim=1)
            clean_miou = per_image_miou(clean_cm.update(clean_pred, masks)).tolist()
            adv_miou = per_image_miou(adv_cm.update(adv_pred, masks)).tolist()
            delta = (adv - images).flatten(1)
            for j, index in enumerate(batch_indices):
                _write_outputs(
                    out,
                    index,
                    images[j],
                    adv[j],
                    masks[j],
                    clean_pred[j],
                    adv_pred[j],
                    clean_miou[j],
                    adv_miou[j],
                    num_classes=num_classes,
                    ignore_index=ignore_index,
                    title=f"{attack} eps={adversary.eps:g}",
                )
                per_image.append(
                    {
                        "index": index,
                        "clean_miou": clean_miou[j],
                        "adversarial_miou": adv_miou[j],
                        "linf": float(delta[j].abs().max()),
                        "l2": float(delta[j].norm(p=2)),
                    }
                )
            progress.advance(task, len(batch_indices))
    seconds = time.perf_counter() - started
    clean_scores = clean_cm.scores(names, free_class)
    adv_scores = adv_cm.scores(names, free_class)
    summary = {
        "attack": adversary.describe(),
        "model": model_info,
        "dataset": {"name": name, "split": split, "kwargs": data_kwargs},
        "num_images": len(indices),
        "clean": clean_scores.to_dict(),
        "adversarial": adv_scores.to_dict(),
        "per_image": per_image,
        "seconds": seconds,
        "device": str(run_device),
    }
    atomic_write_text(
        out / "summary.json", json.dumps(_clean_json(summary), indent=2, allow_nan=False) + "\n"
    )
    _print_table(console, clean_scores, adv_scores, title=f"{attack} on {len(indices)} images")
    console.print(
        f"wrote {len(indices)} images, perturbations and panels to {out} ({seconds:.1f} s)"
    )


def _write_outputs(
    out: Path,
    index: int,
    image: Any,
    adv: Any,
    mask: Any,
    clean_pred: Any,
    adv_pred: Any,
    clean_miou: float,
    adv_miou: float,
    *,
    num_classes: int,
    ignore_index: int,
    title: str,
) -> None:
    from PIL import Image

    name = f"{index:05d}.png"
    _save_png(Image.fromarray(_to_uint8_image(adv)), out / "adversarial" / name)
    delta = adv - image
    peak = float(delta.abs().max())
    amplified = 0.5 + delta / (2 * peak) if peak > 0 else delta + 0.5
    _save_png(Image.fromarray(_to_uint8_image(amplified)), out / "perturbation" / name)
    tiles = [
        _to_uint8_image(image),
        _mask_rgb(mask, num_classes, ignore_index),
        _mask_rgb(clean_pred, num_classes, ignore_index),
        _mask_rgb(adv_pred, num_classes, ignore_index),
    ]
    titles = [
        "image",
        "ground truth",
        f"clean mIoU {_fmt(clean_miou, 3)}",
        f"adversarial mIoU {_fmt(adv_miou, 3)}",
    ]
    strip = (
        f"#{index}  {title}  clean mIoU {_fmt(clean_miou, 3)} -> adversarial "
        f"{_fmt(adv_miou, 3)}  (max|delta| {peak:.4f})"
    )
    _save_png(_panel(tiles, titles, strip), out / "panels" / name)


def _save_png(image: Any, path: Path) -> None:
    """Write a PIL image as PNG atomically (a clear error when the disk is full)."""
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    atomic_write_bytes(path, buffer.getvalue())


def _print_table(console: Console, clean: Any, adv: Any, *, title: str) -> None:
    table = Table(title=title, title_justify="left", show_edge=False)
    for column in ("metric", "clean", "adversarial", "change"):
        table.add_column(column, justify="left" if column == "metric" else "right")

    def row(label: str, a: float | None, b: float | None) -> None:
        change = None if a is None or b is None else b - a
        table.add_row(label, _fmt(a), _fmt(b), _fmt(change) if change is not None else "-")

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
