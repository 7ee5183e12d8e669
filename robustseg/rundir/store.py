"""Atomic reads and writes of a bench output directory (its layout: :mod:`.layout`).

Every file is written atomically, and a cell's ``.json`` is written after its ``.npy``, so
a cell is either absent or complete; a run killed at any point resumes from the cache.
Every record carries its own digest and the digests of its files (:mod:`robustseg._digest`),
checked where the cache is read: a cell or training whose files are missing, damaged,
edited or were written before digests were recorded counts as not cached, with one warning
per file, and is computed again. Every training and cell record names the machine of the
process that computed it (``machine``, :func:`~robustseg._provenance.machine_info`): with
shards, workers, a resumed run or a cache copied between hosts, that is not the machine
that assembles the results.
The hashes cover everything that determines a result (see :mod:`robustseg.bench.identity`:
the resolved data, model, defense, training settings, seed, attack, library versions and
source), so identical work is never redone and different work is never mixed.
"""

from __future__ import annotations

import io
import json
import logging
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robustseg._atomic import atomic_write_bytes, atomic_write_json, json_ready
from robustseg._digest import (
    DIGEST_KEY,
    Verdict,
    file_sha256,
    record_verdict,
    sha256_hex,
    sign,
    unsigned,
    warn_once,
)
from robustseg._provenance import machine_info
from robustseg.errors import CheckpointError, ConfigError
from robustseg.rundir.layout import RunDir
from robustseg.rundir.results import BenchResults, run_independent

logger = logging.getLogger(__name__)

__all__ = ["FILES_KEY", "BenchStore"]

#: The key of a cell record that maps each of the cell's files (its ``.npy``, its images)
#: to its SHA-256.
FILES_KEY = "file_sha256"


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
        """The record of a finished training, or ``None``: also when its ``done.json``, its
        checkpoint or the checkpoint's sidecar is missing or does not match its recorded
        digest (said once per file), so that the training is done again
        (:meth:`discard_stale_training`)."""
        if not self.training_done(train_hash).exists():
            return None
        record, problem = self._finished(train_hash)
        if problem is not None:
            self._warn_stale(train_hash, problem)
        return record

    def discard_stale_training(self, train_hash: str) -> None:
        """Remove the folder of a training that cannot be used as it is, saying which file
        and why, so that it is trained again from the start (not resumed from its last
        state): a finished one whose ``done.json``, checkpoint or sidecar is missing or
        not intact, or an unfinished one with a checkpoint or training state that is not
        intact. A folder of an unfinished or intact training is kept."""
        if self.training_done(train_hash).exists():
            problem = self._finished(train_hash)[1]
        else:
            problem = self._damaged_partial(train_hash)
        if problem is not None:
            self._warn_stale(train_hash, problem)
            shutil.rmtree(self.train_dir(train_hash))

    def _warn_stale(self, train_hash: str, problem: tuple[Path, str]) -> None:
        file, what = problem
        where = file.relative_to(self.root).as_posix()
        warn_once(logger, file, f"training {train_hash}: {where} {what}, so it is trained again")

    def _finished(self, train_hash: str) -> tuple[dict[str, Any] | None, tuple[Path, str] | None]:
        """``(record, None)`` of an intact finished training, else ``(None, (file, what is
        wrong with it))``."""
        done = self.training_done(train_hash)
        record = _read_json(done)
        verdict = Verdict.MISMATCH if record is None else record_verdict(record)
        if record is None or verdict is not Verdict.INTACT:
            return None, (done, verdict.describe())
        problem = self._checkpoint_problem(record)
        return (None, problem) if problem is not None else (unsigned(record), None)

    def _checkpoint_problem(self, record: dict[str, Any]) -> tuple[Path, str] | None:
        """The first file of ``record``'s checkpoint that is missing or not intact."""
        from robustseg.models.checkpoint import checkpoint_verdict

        checkpoint = record.get("checkpoint")
        if not isinstance(checkpoint, str):
            return None
        path = self.root / checkpoint
        for file in (path, path.with_suffix(".json")):
            if not file.is_file():
                return file, "is missing"
        try:
            file, verdict = checkpoint_verdict(path)
        except CheckpointError as exc:
            return path, f"cannot be read ({exc.message})"
        return None if verdict is Verdict.INTACT else (file, verdict.describe())

    def _damaged_partial(self, train_hash: str) -> tuple[Path, str] | None:
        """The first checkpoint or training state of an unfinished training that is not
        intact (it would be resumed from)."""
        from robustseg.models.safetensors_file import safetensors_verdict

        folder = self.train_dir(train_hash)
        for file in sorted(folder.glob("*.safetensors")) if folder.is_dir() else []:
            try:
                verdict = safetensors_verdict(file)
            except CheckpointError as exc:
                return file, f"cannot be read ({exc.message})"
            if verdict is not Verdict.INTACT:
                return file, verdict.describe()
        return None

    def finish_training(self, train_hash: str, record: dict[str, Any]) -> None:
        """Mark a training finished (after its checkpoint is written), with the record's
        digest and, unless the record names one, this process's machine."""
        atomic_write_json(
            self.training_done(train_hash), sign({"machine": machine_info(), **record})
        )

    # ------------------------------------------------------------------ cells
    def cell(self, cell_hash: str) -> tuple[dict[str, Any], np.ndarray] | None:
        """A cached cell's record and per-image confusion matrices, or ``None``: also when
        one of its files is missing or does not match its recorded digest (said once per
        file, see :meth:`cell_intact`)."""
        record = self._intact_cell(cell_hash)
        if record is None:
            return None
        try:
            matrices = np.load(self.cell_npy(cell_hash), allow_pickle=False)
        except (OSError, ValueError):
            return None
        return {k: v for k, v in record.items() if k not in (DIGEST_KEY, FILES_KEY)}, matrices

    def has_cell(self, cell_hash: str) -> bool:
        """Whether the cell's files are there, without reading them (see :meth:`cell_intact`)."""
        return self.cell_json(cell_hash).is_file() and self.cell_npy(cell_hash).is_file()

    def cell_intact(self, cell_hash: str) -> bool:
        """Whether the cell is cached and its record and every file it lists match their
        recorded digests. A cell that does not is warned about (once per file) and counts
        as not cached, so the bench evaluates it again and overwrites its files."""
        return self._intact_cell(cell_hash) is not None

    def cell_file(self, cell_hash: str, path: Path) -> Path | None:
        """``path`` when it is one of the files an intact cell lists (a patch or universal
        image), else ``None``."""
        record = self._intact_cell(cell_hash)
        listed = {} if record is None else record[FILES_KEY]
        return path if path.parent == self.cells and path.name in listed else None

    def _intact_cell(self, cell_hash: str) -> dict[str, Any] | None:
        """The record as stored when it and every file it lists are intact, else ``None``
        (warned about unless the cell is simply not there)."""
        path = self.cell_json(cell_hash)
        if not path.exists():
            return None
        record = _read_json(path)
        problem = self._cell_problem(cell_hash, record)
        if problem is None:
            return record
        file, what = problem
        where = file.relative_to(self.root).as_posix()
        warn_once(logger, file, f"cell {cell_hash}: {where} {what}, so it is evaluated again")
        return None

    def _cell_problem(
        self, cell_hash: str, record: dict[str, Any] | None
    ) -> tuple[Path, str] | None:
        """The first file of a cell (its record, then the files it lists) that is missing
        or does not match its recorded digest, with what is wrong with it."""
        npy = self.cell_npy(cell_hash)
        verdict = Verdict.MISMATCH if record is None else record_verdict(record)
        if record is None or verdict is not Verdict.INTACT:
            return self.cell_json(cell_hash), verdict.describe()
        listed = record.get(FILES_KEY)
        if not isinstance(listed, dict) or npy.name not in listed:
            return npy, Verdict.UNRECORDED.describe()
        for name, digest in listed.items():
            file = self.cells / name
            if not file.is_file():
                return file, "is missing"
            if file_sha256(file) != digest:
                return file, Verdict.MISMATCH.describe()
        return None

    def write_cell(
        self,
        cell_hash: str,
        record: dict[str, Any],
        matrices: np.ndarray,
        files: Sequence[Path] = (),
    ) -> None:
        """Store a cell: the matrices first, then the record that marks it complete, which
        records the digests of the matrices and of ``files`` (the cell's images, already
        written into the cells folder) and its own; unless the record names a ``machine``,
        this process's.

        Raises:
            ValueError: a file of ``files`` is not in the cells folder.
        """
        buffer = io.BytesIO()
        np.save(buffer, matrices, allow_pickle=False)
        data = buffer.getvalue()
        atomic_write_bytes(self.cell_npy(cell_hash), data)
        digests = {self.cell_npy(cell_hash).name: sha256_hex(data)}
        for file in map(Path, files):
            if file.parent != self.cells:
                raise ValueError(f"Expected a file in {self.cells}, but got {file}")
            digests[file.name] = file_sha256(file)
        signed = sign({"machine": machine_info(), **record, FILES_KEY: digests})
        atomic_write_json(self.cell_json(cell_hash), signed)


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, ValueError):  # a damaged file may not even be UTF-8
        return None
    return data if isinstance(data, dict) else None
