"""The bench's ONNX exports: each training's best checkpoint, written once and kept.

With the config's ``export`` key (:mod:`robustseg.bench.export_settings`) every finished
training's best checkpoint is exported to ``OUT/exports/<model>__<defense>.onnx`` (and an
INT8 copy with ``int8``), and its record (``done.json``) gets the files' paths, digests and
parity. A rerun keeps an export whose record names the same checkpoint digest and settings
and whose files are still those it names; otherwise it is written again.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from robustseg._digest import file_sha256
from robustseg.bench.grid import PreparedGrid
from robustseg.export.checkpoint_export import export_checkpoint
from robustseg.export.metadata import source_digest
from robustseg.export.quantize import quantize_onnx
from robustseg.rundir.store import BenchStore

__all__ = ["ensure_export"]

_NATIVE_PROBE = 64


def _probe_size(image_size: Any) -> tuple[int, int]:
    if isinstance(image_size, int):
        return image_size, image_size
    if isinstance(image_size, (list, tuple)):
        return int(image_size[0]), int(image_size[1])
    return _NATIVE_PROBE, _NATIVE_PROBE  # "native": one probe size for every image size


def _current(store: BenchStore, recorded: Any, digest: str, settings: dict[str, Any]) -> bool:
    """Whether the recorded export is of this checkpoint and settings, its files intact."""
    if not isinstance(recorded, dict) or recorded.get("settings") != settings:
        return False
    files = [recorded] + ([recorded["int8"]] if recorded.get("int8") else [])
    for entry in files:
        path = store.root / str(entry.get("path"))
        if not path.is_file() or file_sha256(path) != entry.get("sha256"):
            return False
    return source_digest(store.root / str(recorded["path"])) == digest


def ensure_export(prep: PreparedGrid, store: BenchStore, record: dict[str, Any]) -> dict[str, Any]:
    """The training ``record`` with its ``export``: the recorded one when it is current,
    else a new export (and INT8 copy) written and recorded in ``done.json``.

    Raises:
        ExportError: the export does not compute the checkpoint's logits (nothing written).
    """
    settings = dict(prep.config.export or {})
    checkpoint = store.root / record["checkpoint"]
    digest = file_sha256(checkpoint)
    if _current(store, record.get("export"), digest, settings):
        return record
    out = store.export_file(record["model"], record["defense"])
    options = {k: v for k, v in settings.items() if k not in ("int8", "input_range")}
    report = export_checkpoint(
        checkpoint, out, value_range=settings["input_range"],
        image_size=_probe_size(prep.config.image_size), **options,
    )  # fmt: skip
    export = {
        "path": _relative(store, out), "sha256": report.sha256, "source_sha256": digest,
        "settings": settings, "parity": report.parity.to_dict() if report.parity else None,
        "seconds": report.seconds, "int8": None,
    }  # fmt: skip
    if settings.get("int8"):
        int8_out = store.export_file(record["model"], record["defense"], int8=True)
        calibration = prep.train_set if settings["int8"] == "static" else None
        quantized = quantize_onnx(out, int8_out, mode=settings["int8"], calibration=calibration)
        export["int8"] = {**quantized.to_dict(), "path": _relative(store, int8_out),
                          "source": _relative(store, out)}  # fmt: skip
    updated = {**record, "export": export}
    store.finish_training(record["train_hash"], updated)
    return updated


def _relative(store: BenchStore, path: Path) -> str:
    return path.relative_to(store.root).as_posix()
