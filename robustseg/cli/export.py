"""``robustseg export``: write a checkpoint as an ONNX file a robot runs (and an INT8 copy).

The file takes the robot's images as they come (``--input-range``, ``--channels``,
``--layout``), with the model's normalisation and class map inside, and is checked against
the torch model on onnxruntime before it is written (:mod:`robustseg.export`). With
``--int8`` an INT8 copy is written beside it, ``dynamic`` or ``static`` (calibrated on
``--calibration NAME[:split]``, by default the checkpoint's training data).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from robustseg.cli import _options as opt
from robustseg.errors import ConfigError, RobustSegError

__all__ = ["export_command", "register"]

#: The library's argument names and the options that set them.
_OPTIONS = {
    "value_range": "--input-range",
    "channels": "--channels",
    "layout": "--layout",
    "exporter": "--exporter",
    "opset": "--opset",
    "tolerance": "--tolerance",
    "image_size": "--image-size",
    "num_calibration": "--num-calibration",
    "mode": "--int8",
    "path": "--checkpoint",
}


def _as_options(exc: RobustSegError) -> RobustSegError:
    """The error with each argument named as its option (``value_range`` -> ``--input-range``)."""
    message = exc.message
    for key, option in _OPTIONS.items():
        message = message.replace(f"argument `{key}`", f"`{option}`").replace(
            f"`{key}`", f"`{option}`"
        )
    return type(exc)(message, hint=exc.hint)


def _image_size(text: str | None) -> tuple[int, int]:
    size = opt.parse_image_size(text) if text is not None else 64
    if size is None or isinstance(size, str):
        raise ConfigError(
            "Expected `--image-size` as SIDE or HxW for an export, but got 'native'",
            hint="an export's probe (and a --static-shape input) has one size",
        )
    from robustseg.datasets.transforms import parse_size  # sides up to MAX_SIDE

    pair = parse_size(size, name="--image-size")
    assert pair is not None  # 'native' was refused above
    return pair


def _calibration(
    checkpoint: Path, text: str | None, dataset_arg: list[str] | None, data_root: str | None
) -> Any:
    """The calibration split of ``--calibration NAME[:split]`` (default: the training data)."""
    from robustseg.datasets.checkpoint_data import checkpoint_data
    from robustseg.models.checkpoint import read_metadata

    name, _, split = (text or "").partition(":")
    overrides = opt.dataset_overrides(dataset_arg, None, data_root)
    try:
        data = checkpoint_data(
            read_metadata(checkpoint), split=split or "train", dataset=name or None,
            overrides=overrides, source=f"Checkpoint '{checkpoint}'",
        )  # fmt: skip
    except ConfigError as exc:
        if name:
            raise
        raise ConfigError(exc.message, hint="name the data: --calibration NAME[:split]") from None
    return data.dataset


_TrainingOption = Annotated[
    str | None,
    typer.Option(help="With a bench --out folder as --checkpoint: its training MODEL/DEFENSE."),
]
_Int8Option = Annotated[
    str | None, typer.Option("--int8", help="Also write an INT8 copy: dynamic or static.")
]
_CalibrationOption = Annotated[
    str | None,
    typer.Option(
        help="DATASETS NAME[:split] of the static INT8 calibration images (default: the "
        "checkpoint's training data, split train)."
    ),
]


def export_command(
    checkpoint: Annotated[
        Path,
        typer.Option(help="A checkpoint file, DIR/best, a run folder, or a bench --out folder."),
    ],
    out: Annotated[Path, typer.Option("--out", help="The ONNX file to write (FILE.onnx).")],
    training: _TrainingOption = None,
    opset: Annotated[int, typer.Option(help="ONNX opset.")] = 17,
    static_shape: Annotated[
        bool, typer.Option("--static-shape", help="Fix batch, height and width to the probe's.")
    ] = False,
    image_size: Annotated[
        str | None,
        typer.Option(
            "--image-size", help="Probe (and static input) size, SIDE or HxW; default 64."
        ),
    ] = None,
    input_range: Annotated[str, typer.Option(help="Input values: 0-1 or 0-255.")] = "0-1",
    channels: Annotated[str, typer.Option(help="Channel order: rgb or bgr.")] = "rgb",
    layout: Annotated[str, typer.Option(help="Layout: nchw or nhwc.")] = "nchw",
    exporter: Annotated[str, typer.Option(help="torch exporter: legacy or dynamo.")] = "legacy",
    tolerance: Annotated[float, typer.Option(help="Largest |logit difference| accepted.")] = 1e-4,
    int8: _Int8Option = None,
    int8_out: Annotated[
        Path | None, typer.Option("--int8-out", help="The INT8 file (default FILE.int8.onnx).")
    ] = None,
    calibration: _CalibrationOption = None,
    dataset_arg: opt.DatasetArgOption = None,
    data_root: opt.DataRootOption = None,
    num_calibration: Annotated[int, typer.Option(help="Calibration images at most.")] = 32,
) -> None:
    """Export a checkpoint to ONNX (checked against torch on onnxruntime before it is
    written) and, with --int8, an INT8 copy; print the parity numbers and digests."""
    from robustseg.cli._checkpoints import resolve_checkpoint
    from robustseg.export.checkpoint_export import export_checkpoint
    from robustseg.models.onnx.convention import InputConvention

    try:
        InputConvention(input_range, channels, layout)  # bad values fail before loading
        if int8 is not None and int8 not in ("dynamic", "static"):
            raise ConfigError(f"Expected `--int8` to be dynamic or static, but got {int8!r}")
        size = _image_size(image_size)
        file = resolve_checkpoint(checkpoint, training)
        options = {"opset": opset, "dynamic": not static_shape, "value_range": input_range,
                   "channels": channels, "layout": layout, "image_size": size,
                   "exporter": exporter, "tolerance": tolerance}  # fmt: skip
        report = export_checkpoint(file, out, **options)
    except RobustSegError as exc:
        raise _as_options(exc) from None
    typer.echo(f"checkpoint {file}")
    typer.echo("\n".join(report.lines()))
    if int8 is not None:
        _int8(file, out, int8_out, int8, (calibration, dataset_arg, data_root), num_calibration)


def _int8(
    checkpoint: Path,
    out: Path,
    int8_out: Path | None,
    mode: str,
    data: tuple[str | None, list[str] | None, str | None],
    num_calibration: int,
) -> None:
    """Write and report the INT8 copy of ``out``."""
    from robustseg.export.quantize import quantize_onnx

    target = int8_out or out.with_name(out.name.removesuffix(".onnx") + ".int8.onnx")
    dataset = _calibration(checkpoint, *data) if mode == "static" or data[0] else None
    try:
        report = quantize_onnx(
            out, target, mode=mode, calibration=dataset, num_calibration=num_calibration
        )
    except RobustSegError as exc:
        raise _as_options(exc) from None
    typer.echo("\n".join(report.lines()))


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("export")(export_command)
