"""``robustseg eval``: a checkpoint's mIoU clean and under an attack at several eps."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from robustseg.cli import _options as opt

__all__ = ["MaxMemoryOption", "SlidingWindowOption", "eval_command", "register"]

MaxMemoryOption = Annotated[
    str | None,
    typer.Option(
        "--max-memory",
        help="Device memory budget, e.g. 4GiB or 500MiB: each batch is split into "
        "micro-batches that fit it (scores unchanged). An out-of-memory error halves the "
        "micro-batch and retries, with or without it.",
    ),
]
SlidingWindowOption = Annotated[
    str | None,
    typer.Option(
        "--sliding-window",
        help="Predict with windows CROP or CROP,STRIDE (N or HxW pixels, e.g. 512,341) slid "
        "over each image, logits averaged where they overlap: for a model trained at a "
        "smaller size than the images.",
    ),
]


def inference_settings(
    max_memory: str | None, sliding_window: str | None
) -> tuple[int | None, Any]:
    """``--max-memory`` in bytes and ``--sliding-window`` as ``(crop, stride)`` (or ``None``).

    Raises:
        ConfigError: a value that is not a memory size or a window.
    """
    from robustseg.engine.microbatch import parse_memory
    from robustseg.models.sliding_window import parse_window

    budget = parse_memory(max_memory, "--max-memory")
    return budget, parse_window(sliding_window) if sliding_window else None


def windowed(model: Any, window: Any, data: Any) -> Any:
    """``model`` itself, or wrapped in a sliding window ``(crop, stride)`` checked against
    the first image of ``data``."""
    from robustseg.models.sliding_window import SlidingWindow

    if window is None:
        return model
    slide = SlidingWindow(model, *window)
    slide.check_fits(data[0][0].shape[-2:], option="--sliding-window")
    return slide


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    return f"{value:.4f}"


def eval_command(
    checkpoint: Annotated[Path, typer.Option(help="A checkpoint file, DIR/best or a run folder.")],
    dataset: Annotated[
        str | None, typer.Option(help="DATASETS name (default: the one it was trained on).")
    ] = None,
    split: opt.SplitOption = "test",
    data_root: opt.DataRootOption = None,
    dataset_arg: opt.DatasetArgOption = None,
    image_size: opt.ImageSizeOption = None,
    attack: Annotated[str, typer.Option(help="ATTACKS name.")] = "pgd",
    eps: Annotated[
        str, typer.Option(help="Comma-separated eps in pixel space [0, 1]; 0 is clean.")
    ] = "0,0.005,0.01",
    steps: opt.StepsOption = None,
    target: opt.TargetOption = None,
    attack_arg: opt.AttackArgOption = None,
    seed: Annotated[int, typer.Option(help="Seed of the attack's random starts.")] = 0,
    batch_size: Annotated[int, typer.Option(help="Images per batch.")] = 8,
    max_images: Annotated[
        int | None, typer.Option(help="Evaluate only the first N images.")
    ] = None,
    device: opt.DeviceOption = "auto",
    out: Annotated[
        Path | None,
        typer.Option(help="JSON results file (default: next to the checkpoint)."),
    ] = None,
    no_progress: opt.NoProgressOption = False,
    max_memory: MaxMemoryOption = None,
    sliding_window: SlidingWindowOption = None,
) -> None:
    """Evaluate a checkpoint clean and under an attack at each eps; print a table, write JSON."""
    from robustseg.attacks.for_dataset import check_attack_name
    from robustseg.engine import resolve_device

    eps_list = opt.parse_eps(eps)
    opt.check_count(max_images, "--max-images")
    opt.check_count(batch_size, "--batch-size")
    attack_args = opt.parse_attack_args(attack_arg)
    check_attack_name(attack)  # unknown names fail before the model is loaded
    budget, window = inference_settings(max_memory, sliding_window)
    dev = resolve_device(device)
    overrides = opt.dataset_overrides(dataset_arg, image_size, data_root)
    checkpoint = _checkpoint_file(checkpoint)
    model, data = _load(checkpoint, dev, window, split=split, dataset=dataset, overrides=overrides)
    spec = {"seed": seed, "steps": steps, "target": target}
    results = [
        _evaluate_at(
            model,
            data.dataset,
            attack if value else None,
            {"eps": value, "args": attack_args, **spec},
            batch_size=batch_size,
            device=dev,
            progress=not no_progress,
            limit=max_images,
            max_memory=budget,
        )
        for value in eps_list
    ]
    _report(checkpoint, out, data, results, {"name": attack, **attack_args, **spec}, model)


def _checkpoint_file(checkpoint: Path) -> Path:
    """The file ``--checkpoint`` names (a file, ``DIR/best`` or a run folder)."""
    from robustseg.models.checkpoint_entry import checkpoint_file

    return checkpoint_file(checkpoint)


def _load(
    checkpoint: Path,
    device: Any,
    window: Any,
    *,
    split: str,
    dataset: str | None,
    overrides: dict[str, Any],
) -> tuple[Any, Any]:
    """The checkpoint's model on ``device`` (in a sliding window if given) and its data."""
    from robustseg.datasets.checkpoint_data import checkpoint_data
    from robustseg.engine import load_model

    model, metadata = load_model(checkpoint, map_location=device)
    data = checkpoint_data(
        metadata,
        split=split,
        dataset=dataset,
        overrides=overrides,
        source=f"Checkpoint '{checkpoint}'",
    )
    data.check_model(model)
    return windowed(model, window, data.dataset), data


def _evaluate_at(
    model: Any, dataset: Any, attack: str | None, spec: dict[str, Any], **settings: Any
) -> dict[str, Any]:
    """The results row of one eps: clean without ``attack``, else under it."""
    from robustseg.attacks.for_dataset import attack_for
    from robustseg.engine import evaluate

    adversary = None if attack is None else attack_for(attack, dataset, **spec)
    label = "clean" if attack is None else f"{attack} eps={spec['eps']:g}"
    result = evaluate(model, dataset, attack=adversary, description=label, **settings)
    return {"eps": spec["eps"], **result.to_dict()}


def _report(
    checkpoint: Path,
    out: Path | None,
    data: Any,
    results: list[dict[str, Any]],
    attack: dict[str, Any],
    model: Any = None,
) -> None:
    """Print the table and write the JSON document (with ``model``'s sliding window, if any)."""
    from robustseg._atomic import atomic_write_text, json_text

    count = results[0]["n_images"]
    table = Table(
        title=f"{checkpoint} on {data.name}/{data.split} ({count} images)",
        title_justify="left",
        show_edge=False,
    )
    for column in ("eps", "mIoU", "pixel acc", "obstacle→free", "free→obstacle", "seconds"):
        table.add_column(column, justify="right")
    for row in results:
        table.add_row(
            "clean" if row["eps"] == 0 else f"{row['eps']:g}",
            _fmt(row["miou"]),
            _fmt(row["pixel_accuracy"]),
            _fmt(row["obstacle_as_free"]),
            _fmt(row["free_as_obstacle"]),
            f"{row['seconds']:.1f}",
        )
    console = Console()
    console.print(table)
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"eval_{checkpoint.stem}_{data.split}_{attack['name']}")
    target = out or checkpoint.with_name(f"{safe}.json")
    described = {**data.describe(), **data.dataset.describe()}
    if count < len(data.dataset):
        described["subset"] = count
    document = {
        "checkpoint": str(checkpoint),
        "dataset": described,
        "attack": {k: v for k, v in attack.items() if v is not None},
        "results": results,
    }
    if hasattr(model, "crop") and hasattr(model, "stride"):  # a SlidingWindow
        document["sliding_window"] = {"crop": model.crop, "stride": model.stride}
    atomic_write_text(target, json_text(document, indent=2) + "\n")
    console.print(f"results: {target}")


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("eval")(eval_command)
