"""The bench's output directory: reports on top, a content-addressed cache below.

::

    OUT/
      bench.json                  the config the reports in OUT belong to
      results.json report.html matrix.csv matrix.md ...   the reports
      .reports.json               the key of the results and report code they were drawn from
      cache/train/<train-hash>/   engine checkpoints and logs; done.json once finished
      cache/cells/<cell-hash>.json  scores of one (trained model, attack, eps)
      cache/cells/<cell-hash>.npy   its per-image confusion matrices [N, C, C]
      cache/cells/<cell-hash>.gallery.npz  the report's gallery (one cell per training)
      cache/cells/<cell-hash>.fitted.safetensors (+ .fitted.json)  a fitted cell's state
      cache/cells/<cell-hash>.patch.png, .scenes.png  a patch cell's patch and scenes
      cache/cells/<cell-hash>.universal.png  a universal cell's perturbation, amplified

Every file is written atomically, and a cell's ``.json`` is written after its ``.npy``, so
a cell is either absent or complete; a run killed at any point resumes from the cache.
The hashes cover everything that determines a result (see :mod:`robustseg.bench.identity`:
the resolved data, model, defense, training settings, seed, attack, library versions and
source), so identical work is never redone and different work is never mixed. No record
holds the output path: a results directory can be copied or moved.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from robustseg._atomic import atomic_write, atomic_write_json
from robustseg.errors import ConfigError

__all__ = ["BenchStore"]


class BenchStore:
    """Paths and atomic reads/writes of one bench output directory.

    Args:
        root: the ``--out`` directory.
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.cells = self.root / "cache" / "cells"
        self.train = self.root / "cache" / "train"
        self.claims = self.root / "cache" / "claims"

    # ------------------------------------------------------------------ config guard
    def claim(self, config: dict[str, Any], config_hash: str, *, overwrite: bool) -> None:
        """Record that the reports in ``root`` belong to this config.

        Raises:
            ConfigError: ``root`` holds reports of a different config and ``overwrite`` is
                false (the cache would be reused, but reports are never mixed).
        """
        marker = self.root / "bench.json"
        if marker.exists() and not overwrite:
            try:
                previous = json.loads(marker.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError) as exc:
                raise ConfigError(f"Cannot read {marker}: {exc}") from None
            if previous.get("config_hash") != config_hash:
                raise ConfigError(
                    f"Output directory {self.root} holds results of a different bench config "
                    f"(hash {previous.get('config_hash')}, this one {config_hash})",
                    hint="choose another --out, or pass --overwrite to replace its reports "
                    "(cached trainings and cells are kept and reused where identical)",
                )
        atomic_write_json(marker, {"config_hash": config_hash, "config": config})

    # ------------------------------------------------------------------ reports
    def reports_current(self, key: str) -> bool:
        """Whether the reports in ``root`` were written from results and report code with
        this key (see :meth:`record_reports`) and are all still there."""
        stamp = _read_json(self.root / ".reports.json")
        if stamp is None or stamp.get("key") != key:
            return False
        files = stamp.get("files")
        return isinstance(files, list) and all((self.root / str(f)).is_file() for f in files)

    def record_reports(self, key: str) -> None:
        """Note that the reports now in ``root`` were written with ``key``."""
        files = sorted(
            p.name
            for p in self.root.iterdir()
            if p.is_file() and not p.name.startswith(".") and p.name != "bench.json"
        )
        atomic_write_json(self.root / ".reports.json", {"key": key, "files": files})

    # ------------------------------------------------------------------ trainings
    def train_dir(self, train_hash: str) -> Path:
        """The engine's output directory of one training."""
        return self.train / train_hash

    def training_record(self, train_hash: str) -> dict[str, Any] | None:
        """The record of a finished training, or ``None``."""
        return _read_json(self.train_dir(train_hash) / "done.json")

    def finish_training(self, train_hash: str, record: dict[str, Any]) -> None:
        """Mark a training finished (after its checkpoint is written)."""
        atomic_write_json(self.train_dir(train_hash) / "done.json", record)

    # ------------------------------------------------------------------ cells
    def cell(self, cell_hash: str) -> tuple[dict[str, Any], np.ndarray] | None:
        """A cached cell's record and per-image confusion matrices, or ``None``."""
        record = _read_json(self.cells / f"{cell_hash}.json")
        if record is None:
            return None
        try:
            matrices = np.load(self.cells / f"{cell_hash}.npy", allow_pickle=False)
        except (OSError, ValueError):
            return None
        return record, matrices

    def fitted_path(self, cell_hash: str) -> Path:
        """Where the fitted state of a universal or patch cell is saved (its sidecar beside
        it, ``.fitted.json``)."""
        return self.cells / f"{cell_hash}.fitted.safetensors"

    def patch_png(self, cell_hash: str) -> Path:
        """Where the patch of a patch cell is saved, as printed."""
        return self.cells / f"{cell_hash}.patch.png"

    def scenes_png(self, cell_hash: str) -> Path:
        """Where the first test scenes with a patch cell's patch placed are saved."""
        return self.cells / f"{cell_hash}.scenes.png"

    def universal_png(self, cell_hash: str) -> Path:
        """Where the perturbation of a universal cell is saved, amplified to be visible."""
        return self.cells / f"{cell_hash}.universal.png"

    def has_cell(self, cell_hash: str) -> bool:
        """Whether the cell is cached (both files are there), without reading it."""
        return all((self.cells / f"{cell_hash}{ext}").is_file() for ext in (".json", ".npy"))

    def write_cell(self, cell_hash: str, record: dict[str, Any], matrices: np.ndarray) -> None:
        """Store a cell: the matrices first, then the record that marks it complete."""

        def write_npy(tmp: Path) -> None:
            buffer = io.BytesIO()
            np.save(buffer, matrices, allow_pickle=False)
            tmp.write_bytes(buffer.getvalue())

        atomic_write(self.cells / f"{cell_hash}.npy", write_npy)
        atomic_write_json(self.cells / f"{cell_hash}.json", record)


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None
