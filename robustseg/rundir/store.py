"""Atomic reads and writes of a bench output directory (its layout: :mod:`.layout`).

Every file is written atomically, and a cell's ``.json`` is written after its ``.npy``, so
a cell is either absent or complete; a run killed at any point resumes from the cache.
The hashes cover everything that determines a result (see :mod:`robustseg.bench.identity`:
the resolved data, model, defense, training settings, seed, attack, library versions and
source), so identical work is never redone and different work is never mixed.
"""

from __future__ import annotations

import io
import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from robustseg._atomic import atomic_write, atomic_write_json, json_ready
from robustseg.errors import ConfigError
from robustseg.rundir.layout import RunDir
from robustseg.rundir.results import BenchResults, run_independent

logger = logging.getLogger(__name__)

__all__ = ["BenchStore"]


class BenchStore(RunDir):
    """The paths of one bench output directory (see :class:`RunDir`) and their atomic
    reads and writes.

    Args:
        root: the ``--out`` directory.
    """

    # ------------------------------------------------------------------ config guard
    def claim(self, config: dict[str, Any], config_hash: str, *, overwrite: bool) -> None:
        """Record that the reports in ``root`` belong to this config.

        Raises:
            ConfigError: ``root`` holds reports of a different config and ``overwrite`` is
                false (the cache would be reused, but reports are never mixed).
        """
        previous = self.claimed_config() if self.bench_json.exists() and not overwrite else None
        if previous is not None and previous.get("config_hash") != config_hash:
            raise ConfigError(
                f"Output directory {self.root} holds results of a different bench config "
                f"(hash {previous.get('config_hash')}, this one {config_hash})",
                hint="choose another --out, or pass --overwrite to replace its reports "
                "(cached trainings and cells are kept and reused where identical)",
            )
        atomic_write_json(self.bench_json, {"config_hash": config_hash, "config": config})

    def claimed_config(self) -> dict[str, Any]:
        """The content of ``bench.json``: ``{"config_hash": str, "config": dict}``.

        Raises:
            ConfigError: it is missing or unreadable, naming it.
        """
        try:
            data = json.loads(self.bench_json.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"Cannot read {self.bench_json}: {exc}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"Cannot read {self.bench_json}: not a JSON object")
        return data

    # ------------------------------------------------------------------ results
    def write_results(self, results: BenchResults) -> None:
        """Write ``results.json``."""
        atomic_write_json(self.results_json, results.to_dict())

    def holds_results(self, results: BenchResults) -> bool:
        """Whether ``results.json`` already holds these results (timing and machine aside)."""
        written = _read_json(self.results_json)
        if written is None:
            return False
        return run_independent(written) == json_ready(results.content())

    # ------------------------------------------------------------------ reports
    def reports_current(self, key: str) -> bool:
        """Whether the reports in ``root`` were written from results and report code with
        this key (see :meth:`record_reports`) and are all still there."""
        stamp = _read_json(self.reports_stamp)
        if stamp is None or stamp.get("key") != key:
            return False
        files = stamp.get("files")
        return isinstance(files, list) and all((self.root / str(f)).is_file() for f in files)

    def record_reports(self, key: str) -> None:
        """Note that the reports now in ``root`` were written with ``key``."""
        files = sorted(
            p.name
            for p in self.root.iterdir()
            if p.is_file() and not p.name.startswith(".") and p != self.bench_json
        )
        atomic_write_json(self.reports_stamp, {"key": key, "files": files})

    def forget_reports(self) -> None:
        """Drop the reports' key: the cache changed, so they are drawn again when published."""
        self.reports_stamp.unlink(missing_ok=True)

    # ------------------------------------------------------------------ trainings
    def training_record(self, train_hash: str) -> dict[str, Any] | None:
        """The record of a finished training, or ``None``: also when its checkpoint (or its
        metadata sidecar) is gone, so that the training is done again."""
        record = _read_json(self.training_done(train_hash))
        if record is None or self._lost_checkpoint(record) is not None:
            return None
        return record

    def discard_stale_training(self, train_hash: str) -> None:
        """Remove the folder of a training marked finished whose checkpoint is gone (saying
        which file was missing), so that it is trained again from the start, not resumed
        from its last state. A folder of an unfinished or intact training is kept."""
        record = _read_json(self.training_done(train_hash))
        lost = None if record is None else self._lost_checkpoint(record)
        if lost is not None:
            logger.warning("training %s: %s is missing, so it is trained again", train_hash, lost)
            shutil.rmtree(self.train_dir(train_hash))

    def _lost_checkpoint(self, record: dict[str, Any]) -> str | None:
        """The first missing file (relative path) of ``record``'s checkpoint, or ``None``."""
        checkpoint = record.get("checkpoint")
        if not isinstance(checkpoint, str):
            return None
        path = self.root / checkpoint
        for file in (path, path.with_suffix(".json")):
            if not file.is_file():
                return file.relative_to(self.root).as_posix()
        return None

    def finish_training(self, train_hash: str, record: dict[str, Any]) -> None:
        """Mark a training finished (after its checkpoint is written)."""
        atomic_write_json(self.training_done(train_hash), record)

    # ------------------------------------------------------------------ cells
    def cell(self, cell_hash: str) -> tuple[dict[str, Any], np.ndarray] | None:
        """A cached cell's record and per-image confusion matrices, or ``None``."""
        record = _read_json(self.cell_json(cell_hash))
        if record is None:
            return None
        try:
            matrices = np.load(self.cell_npy(cell_hash), allow_pickle=False)
        except (OSError, ValueError):
            return None
        return record, matrices

    def has_cell(self, cell_hash: str) -> bool:
        """Whether the cell is cached (both files are there), without reading it."""
        return self.cell_json(cell_hash).is_file() and self.cell_npy(cell_hash).is_file()

    def write_cell(self, cell_hash: str, record: dict[str, Any], matrices: np.ndarray) -> None:
        """Store a cell: the matrices first, then the record that marks it complete."""

        def write_npy(tmp: Path) -> None:
            buffer = io.BytesIO()
            np.save(buffer, matrices, allow_pickle=False)
            tmp.write_bytes(buffer.getvalue())

        atomic_write(self.cell_npy(cell_hash), write_npy)
        atomic_write_json(self.cell_json(cell_hash), record)


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None
