"""The one walker of a bench grid: every training, then its cells, over one claim board.

:class:`Scheduler` walks ``trainings() x cell_plan()`` and computes whatever is neither cached
nor claimed: a training first (its cells wait until it is done, by whichever worker trains
it), then its cells; the gallery of the gallery cell comes with that cell (and is added to
a cached cell that lacks it). A unit is cached when its files match their recorded digests
(:mod:`robustseg.rundir.store`, :mod:`robustseg.rundir.gallery`): one that does not is
warned about and computed again. Every unit is claimed on a board before it is computed and
its result is in the cache before the claim is released:

- :class:`SingleProcessClaims` for a single process (``run_bench``): every claim succeeds
  and nothing is written, so one pass computes everything missing;
- :class:`~robustseg.bench.claims.ClaimBoard` for workers sharing an output directory
  (``--workers``, ``--shard``): claim files, stale claims taken over; a worker walks again
  while units it needs are claimed by others.

Under ``torchrun`` rank 0 reads the cache and takes the claims, and every rank follows its
broadcast decisions (trainings use DDP, evaluations are sharded).
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Protocol

import torch
from rich.console import Console

from robustseg._digest import Verdict
from robustseg.bench.components import ComponentSpec
from robustseg.bench.grid import PreparedGrid
from robustseg.bench.train_and_evaluate import capture_gallery, eval_cell, load_trained, train_one
from robustseg.engine import distributed as _dist
from robustseg.rundir.gallery import gallery_verdict
from robustseg.rundir.store import BenchStore

__all__ = ["ComputedWork", "Scheduler", "SingleProcessClaims", "WorkClaims"]


class WorkClaims(Protocol):
    """How a walker claims a unit of work (a training, a cell, a gallery) before computing
    it, so that no two processes compute it: :class:`SingleProcessClaims` or
    :class:`~robustseg.bench.claims.ClaimBoard`."""

    def try_claim(self, key: str) -> bool:
        """Claim ``key``; ``True`` when this process now holds it."""

    def release(self, key: str) -> None:
        """Give ``key`` back."""

    def close(self) -> None:
        """Release everything held."""


class SingleProcessClaims:
    """The claims of a process alone on its output directory: every claim succeeds and
    nothing is written."""

    def try_claim(self, key: str) -> bool:
        """Always ``True``: nobody else computes."""
        return True

    def release(self, key: str) -> None:
        """Nothing to give back."""

    def close(self) -> None:
        """Nothing to release."""


@dataclass
class ComputedWork:
    """What one walk computed in this process (the rest it found in the cache or left to
    other workers).

    Attributes:
        trained: train hashes trained here.
        cells: cell hashes evaluated here.
        galleries: cell hashes whose gallery was added to an already cached cell.
        diagnostics: keys of the gradient-masking diagnostics evaluated here (filled by
            the runner after the walk).
        seconds: time spent training (``train``) and evaluating (``eval``).
    """

    trained: list[str] = field(default_factory=list)
    cells: list[str] = field(default_factory=list)
    galleries: list[str] = field(default_factory=list)
    diagnostics: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=lambda: {"train": 0.0, "eval": 0.0})


class Scheduler:
    """Computes the uncached units of ``trainings`` (default: all) of a prepared grid.

    Args:
        prep: the prepared grid.
        store: the output directory's cache.
        board: where units are claimed (the main rank's; ``None`` on other ranks).
        worker: the worker's name, recorded with what it computed and in
            ``OUT/cache/workers/<worker>.jsonl``; ``None`` records nothing.
        trainings: the (model, defense) trainings to walk (a shard's share).
        progress: progress bars.
        console: where to print.
        on_training_walked: called on the main rank after each training's cells were walked.
    """

    def __init__(
        self,
        prep: PreparedGrid,
        store: BenchStore,
        board: WorkClaims | None,
        *,
        worker: str | None = None,
        trainings: Sequence[tuple[ComponentSpec, ComponentSpec]] | None = None,
        progress: bool = False,
        console: Console | None = None,
        on_training_walked: Callable[[], None] | None = None,
    ) -> None:
        self.prep, self.store, self.board, self.worker = prep, store, board, worker
        self.trainings = list(prep.trainings() if trainings is None else trainings)
        self.progress = progress
        self.console = console or Console(quiet=not progress)
        self.on_training_walked = on_training_walked
        self.summary = ComputedWork()
        self._log: Path | None = None
        if worker is not None:
            self._log = store.worker_log(worker)

    def run(self, *, poll_s: float = 1.0) -> ComputedWork:
        """Walk until every unit of the trainings is cached (waiting ``poll_s`` between walks
        while others hold what is left), then release the board."""
        try:
            while True:
                waiting, worked = self.walk()
                if not waiting:
                    return self.summary
                if not worked:
                    time.sleep(poll_s)
        finally:
            if self.board is not None:
                self.board.close()

    def walk(self) -> tuple[bool, bool]:
        """One pass over the trainings: ``(waiting for others, computed something)``."""
        done = len(self.summary.trained) + len(self.summary.cells) + len(self.summary.galleries)
        waiting = False
        for model_spec, defense_spec in self.trainings:
            record = self._training(model_spec, defense_spec)
            if record is None:
                waiting = True  # another worker trains it: its cells wait
                continue
            waiting = self._cells(record) or waiting
            if self.on_training_walked is not None and _dist.is_main():
                self.on_training_walked()
        worked = len(self.summary.trained) + len(self.summary.cells) + len(self.summary.galleries)
        return waiting, worked > done

    # ------------------------------------------------------------------ units
    def _training(self, model_spec: ComponentSpec, defense_spec: ComponentSpec) -> Any:
        record = self._trained(model_spec, defense_spec)
        if record is None or not self.prep.config.export:
            return record
        from robustseg.bench.exports import ensure_export

        return _dist.run_on_main(partial(ensure_export, self.prep, self.store, record))

    def _trained(self, model_spec: ComponentSpec, defense_spec: ComponentSpec) -> Any:
        """The record of a finished training: cached, trained now, or ``None`` while
        another worker trains it."""
        train_hash = self.prep.keys.train_hash(model_spec, defense_spec)
        done = partial(self.store.training_record, train_hash)
        record = _dist.run_on_main(done)
        if record is not None:
            return record
        key = f"train-{train_hash}"
        if not self._claim(key, done):
            return _dist.run_on_main(done)  # finished meanwhile, or still another's (None)
        with self._released_on_error(key):
            record = train_one(
                self.prep,
                self.store,
                model_spec,
                defense_spec,
                progress=self.progress,
                console=self.console,
                worker=self.worker,
            )
        self._finish(key, "train", train_hash)
        self.summary.trained.append(train_hash)
        self.summary.seconds["train"] += record["seconds"]
        return record

    def _cells(self, record: dict[str, Any]) -> bool:
        """Evaluate the uncached cells of a training; ``True`` while some are another's."""
        model: torch.nn.Module | None = None
        waiting = False
        clean_hash = self.prep.keys.cell_hash(record["train_hash"], None, 0.0)
        for cell in self.prep.cell_plan():
            cell_hash = self.prep.cell_hash(record["train_hash"], cell)
            if self.prep.is_gallery_cell(cell) and not _dist.run_on_main(
                partial(self._cell_done, clean_hash)
            ):
                # The gallery is chosen against the clean cell (clean first in the plan):
                # while another worker still computes it, come back later rather than
                # cache this cell without its gallery and capture it again afterwards.
                waiting = True
                continue
            if self._claim(f"cell-{cell_hash}", partial(self._cell_done, cell_hash)):
                model = model or load_trained(self.prep, self.store, record)
                with self._released_on_error(f"cell-{cell_hash}"):
                    info, _ = eval_cell(
                        self.prep,
                        self.store,
                        record,
                        model,
                        cell,
                        progress=self.progress,
                        console=self.console,
                        worker=self.worker,
                    )
                self._finish(f"cell-{cell_hash}", "cell", cell_hash)
                self.summary.cells.append(cell_hash)
                self.summary.seconds["eval"] += info["seconds"] + info.get("fit_seconds", 0.0)
            elif not _dist.run_on_main(partial(self._cell_done, cell_hash)):
                waiting = True
            elif self.prep.is_gallery_cell(cell) and self._claim(
                f"gallery-{cell_hash}", partial(self._has_gallery, cell_hash)
            ):
                model = model or load_trained(self.prep, self.store, record)
                self._add_gallery(record, model, cell.attack, cell.column, cell_hash)
        return waiting

    def _add_gallery(
        self,
        record: dict[str, Any],
        model: torch.nn.Module,
        attack_spec: ComponentSpec | None,
        eps: float,
        cell_hash: str,
    ) -> None:
        """Capture the gallery of a cell cached without one (cached before it became the
        gallery cell, e.g. by a run with other eps or attacks)."""
        key = f"gallery-{cell_hash}"
        with self._released_on_error(key):
            cached = self.store.cell(cell_hash) if _dist.is_main() else None
            if cached is not None and attack_spec is not None:
                capture_gallery(self.prep, self.store, record, model, attack_spec, eps, cached[1])
        self._finish(key, "gallery", cell_hash)
        self.summary.galleries.append(cell_hash)

    # ------------------------------------------------------------------ claims
    def _cell_done(self, cell_hash: str) -> bool | None:
        # Verified: a cell whose files do not match their digests is computed again.
        return True if self.store.cell_intact(cell_hash) else None

    def _has_gallery(self, cell_hash: str) -> bool | None:
        intact = gallery_verdict(self.store.root, cell_hash) is Verdict.INTACT
        return True if intact else None

    def _claim(self, key: str, done: Callable[[], Any]) -> bool:
        """The main rank claims ``key`` unless ``done()``; every rank gets the decision."""

        def decide() -> bool:
            board = self.board
            if board is None or done() is not None or not board.try_claim(key):
                return False
            if done() is not None:  # finished between the check and the claim
                board.release(key)
                return False
            return True

        return _dist.run_on_main(decide)

    def _finish(self, key: str, unit: str, unit_hash: str) -> None:
        if not _dist.is_main():
            return
        if self._log is not None:
            self._log.parent.mkdir(parents=True, exist_ok=True)
            entry = {"unit": unit, "hash": unit_hash, "worker": self.worker}
            with self._log.open("a", encoding="utf-8") as handle:
                handle.write(json.dumps(entry) + "\n")
        if self.board is not None:
            self.board.release(key)

    @contextlib.contextmanager
    def _released_on_error(self, key: str) -> Iterator[None]:
        """Give the claim ``key`` back when the work under it fails (or is interrupted)."""
        try:
            yield
        except BaseException:
            if self.board is not None:
                self.board.release(key)
            raise
