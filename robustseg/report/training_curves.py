"""The report's training section: per-epoch tables and loss / validation-mIoU curves of
every cached training, read from the engine's logs."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robustseg.report import plots
from robustseg.rundir.layout import RunDir
from robustseg.rundir.results import BenchResults

__all__ = ["TrainingLog", "TrainingSection", "build_training", "read_metrics"]
#: The loss term charted for every training (the objective); else its first term.
TOTAL = "total"


@dataclass
class TrainingLog:
    """One training: its per-epoch table and notes on its log file."""

    name: str
    columns: list[str]
    rows: list[list[str]]
    notes: list[str] = field(default_factory=list)


@dataclass
class TrainingSection:
    """Every training's log; the loss and the validation mIoU of all of them, one chart each.

    Two charts whatever the number of trainings: one line per training in each.
    """

    logs: list[TrainingLog] = field(default_factory=list)
    loss_chart: plots.Chart | None = None
    val_chart: plots.Chart | None = None


def read_metrics(path: Path) -> tuple[list[dict[str, Any]], str | None]:
    """The epoch records of a ``metrics.jsonl`` and a note on what could not be read.

    Args:
        path: the log file.

    Returns:
        ``(records, note)``; records without an int ``epoch`` and unreadable lines are
        skipped (and counted in the note); a missing file gives no records and a note.
    """
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        return [], f"no training log ({path.name}) in the cache"
    except OSError as exc:
        return [], f"cannot read {path.name}: {exc}"
    records, bad = [], 0
    for line in filter(str.strip, lines):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            bad += 1
            continue
        if isinstance(record, dict) and isinstance(record.get("epoch"), int):
            records.append(record)
    return records, (f"{bad} unreadable line(s) in {path.name} skipped" if bad else None)


def _num(value: Any, digits: int, kind: str = "f") -> str:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return "–"
    return f"{value:.{digits}{kind}}"


def _series(records: list[dict[str, Any]], read: Any) -> list[tuple[float, float]]:
    values = [(float(r["epoch"]), read(r)) for r in records]
    return [(x, float(y)) for x, y in values if isinstance(y, (int, float))]


def _terms(records: list[dict[str, Any]]) -> list[str]:
    terms: list[str] = []
    for record in records:
        terms += [k for k in record.get("train") or {} if k not in terms]
    return terms


def _log(name: str, records: list[dict[str, Any]], terms: list[str]) -> TrainingLog:
    rows = []
    for r in records:
        train = r.get("train") or {}
        rows.append(
            [
                str(r["epoch"]),
                *[_num(train.get(term), 4) for term in terms],
                _num(r.get("val_miou"), 3),
                _num(r.get("lr"), 3, "g"),
                _num(r.get("seconds"), 1),
            ]
        )
    return TrainingLog(name, ["epoch", *terms, "val mIoU", "lr", "seconds"], rows)


def _chart(series: dict[str, list[tuple[float, float]]], what: str, label: str) -> plots.Chart:
    fig = plots.line_figure(series, title=f"{what} per epoch", x_label="epoch", y_label=label)
    return plots.chart(fig, f"{what} per epoch, one line per training (values in the tables)")


def build_training(out: Path, results: BenchResults, *, charts: bool) -> TrainingSection:
    """The training section: one log per finished training of ``results``.

    Args:
        out: the bench output directory (each training's ``RunDir.metrics_log``).
        results: its results.
        charts: draw the two charts (matplotlib is installed).

    Returns:
        The section (no logs when no training has finished).
    """
    section = TrainingSection()
    losses: dict[str, list[tuple[float, float]]] = {}
    vals: dict[str, list[tuple[float, float]]] = {}
    single_model = len({t.model for t in results.trainings}) == 1
    run_dir = RunDir(out)
    for t in results.trainings:
        name = f"{t.model} / {t.defense}"
        records, note = read_metrics(run_dir.metrics_log(t.train_hash))
        terms = _terms(records)
        section.logs.append(_log(name, records, terms))
        section.logs[-1].notes += [note] if note else []
        short = t.defense if single_model else name
        term = TOTAL if TOTAL in terms else (terms[0] if terms else None)
        if term and (points := _series(records, lambda r, k=term: (r.get("train") or {}).get(k))):
            losses[f"{short} ({term})" if term != TOTAL else short] = points
        if points := _series(records, lambda r: r.get("val_miou")):
            vals[short] = points
    if charts and losses:
        section.loss_chart = _chart(losses, "training loss", "loss")
    if charts and vals:
        section.val_chart = _chart(vals, "validation mIoU", "val mIoU")
    return section
