"""``robustseg eval``: a checkpoint's mIoU clean and under an attack at several eps."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from robustseg.cli._options import parse_assignments, parse_eps, parse_image_size
from robustseg.errors import ConfigError

__all__ = ["eval_command", "register"]


def _first_items(base: Any, length: int) -> Any:
    """The first ``length`` items of a dataset (``--max-images``), keeping its metadata."""
    from robustseg.datasets.base import SegDataset

    class FirstItems(SegDataset):
        """A prefix of ``base``."""

        def __init__(self) -> None:
            self.splits = (base.split,)
            super().__init__(
                base.split,
                base.class_names,
                ignore_index=base.ignore_index,
                free_class=base.free_class,
            )
            self.length = min(length, len(base))

        def __len__(self) -> int:
            return self.length

        def __getitem__(self, index: int) -> Any:
            if not 0 <= index < self.length:
                raise IndexError(index)
            return base[index]

        def describe(self) -> dict[str, Any]:
            """The base dataset's description with the subset length."""
            return {**base.describe(), "subset": self.length}

    return FirstItems()


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    return f"{value:.4f}"


def eval_command(
    checkpoint: Annotated[Path, typer.Option(help="A .safetensors checkpoint (e.g. DIR/best).")],
    dataset: Annotated[
        str | None, typer.Option(help="DATASETS name (default: the one it was trained on).")
    ] = None,
    split: Annotated[str, typer.Option(help="Split to evaluate.")] = "test",
    data_root: Annotated[str | None, typer.Option(help="Dataset root directory.")] = None,
    dataset_arg: Annotated[
        list[str] | None, typer.Option("--dataset-arg", help="Dataset argument key=value.")
    ] = None,
    image_size: Annotated[
        str | None, typer.Option(help="Resize to SIDE or HxW (default: as trained).")
    ] = None,
    attack: Annotated[str, typer.Option(help="ATTACKS name.")] = "pgd",
    eps: Annotated[
        str, typer.Option(help="Comma-separated eps in pixel space [0, 1]; 0 is clean.")
    ] = "0,0.005,0.01",
    steps: Annotated[int | None, typer.Option(help="Attack iterations.")] = None,
    attack_arg: Annotated[
        list[str] | None, typer.Option("--attack-arg", help="Attack argument key=value.")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the attack's random starts.")] = 0,
    batch_size: Annotated[int, typer.Option(help="Images per batch.")] = 8,
    max_images: Annotated[
        int | None, typer.Option(help="Evaluate only the first N images.")
    ] = None,
    device: Annotated[str, typer.Option(help="auto, cpu, cuda, cuda:N.")] = "auto",
    out: Annotated[
        Path | None,
        typer.Option(help="JSON results file (default: next to the checkpoint)."),
    ] = None,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="No progress bars.")] = False,
) -> None:
    """Evaluate a checkpoint clean and under an attack at each eps; print a table, write JSON."""
    from robustseg._atomic import atomic_write_text
    from robustseg.engine import evaluate, load_model, resolve_device
    from robustseg.engine._io import dumps
    from robustseg.registry import ATTACKS, DATASETS

    console = Console()
    eps_list = parse_eps(eps)
    attack_kwargs = parse_assignments(attack_arg, option="--attack-arg")
    if steps is not None:
        attack_kwargs["steps"] = steps
    attack_kwargs.setdefault("seed", seed)
    ATTACKS.entry(attack)  # unknown names fail before the model is loaded
    dev = resolve_device(device)
    model, metadata = load_model(checkpoint, map_location=dev)

    trained = metadata.get("cli") or {}
    name = dataset or trained.get("dataset")
    if name is None:
        raise ConfigError(
            f"Checkpoint '{checkpoint}' does not say which dataset it was trained on",
            hint="pass --dataset",
        )
    data_kwargs: dict[str, Any] = {}
    if name == trained.get("dataset"):
        data_kwargs.update(trained.get("dataset_kwargs") or {})
    data_kwargs.pop("augment", None)
    data_kwargs.update(parse_assignments(dataset_arg, option="--dataset-arg"))
    if image_size is not None:
        data_kwargs["image_size"] = parse_image_size(image_size)
    if data_root is not None:
        data_kwargs["root"] = data_root
    data = DATASETS.create(name, split=split, **data_kwargs)
    if max_images is not None:
        data = _first_items(data, max_images)
    if getattr(model, "num_classes", data.num_classes) != data.num_classes:
        raise ConfigError(
            f"The checkpoint predicts {model.num_classes} classes, but dataset '{name}' has "
            f"{data.num_classes}"
        )

    rows = []
    for value in eps_list:
        attacker = None if value == 0 else ATTACKS.create(attack, eps=value, **attack_kwargs)
        label = "clean" if attacker is None else f"{attack} eps={value:g}"
        result = evaluate(
            model,
            data,
            attack=attacker,
            batch_size=batch_size,
            device=dev,
            progress=not no_progress,
            description=label,
        )
        rows.append({"eps": value, **result.to_dict()})

    table = Table(
        title=f"{checkpoint} on {name}/{split} ({len(data)} images)",
        title_justify="left",
        show_edge=False,
    )
    for column in ("eps", "mIoU", "pixel acc", "obstacle→free", "free→obstacle", "seconds"):
        table.add_column(column, justify="right")
    for row in rows:
        table.add_row(
            "clean" if row["eps"] == 0 else f"{row['eps']:g}",
            _fmt(row["miou"]),
            _fmt(row["pixel_accuracy"]),
            _fmt(row["obstacle_as_free"]),
            _fmt(row["free_as_obstacle"]),
            f"{row['seconds']:.1f}",
        )
    console.print(table)
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"eval_{checkpoint.stem}_{split}_{attack}")
    target = out or checkpoint.with_name(f"{safe}.json")
    document = {
        "checkpoint": str(checkpoint),
        "dataset": {"name": name, "split": split, "kwargs": data_kwargs, **data.describe()},
        "attack": {"name": attack, **attack_kwargs},
        "results": rows,
    }
    atomic_write_text(target, dumps(document, indent=2) + "\n")
    console.print(f"results: {target}")


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("eval")(eval_command)
