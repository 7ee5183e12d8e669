"""The report's training curves: the engine's per-epoch log of every cached training."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robustseg.bench.results import BenchResults
from robustseg.report import plots

__all__ = ["METRICS_LOG", "TrainingLog", "TrainingSection", "build_training"]

#: The engine's per-epoch log in a training's cache folder.
METRICS_LOG = "metrics.jsonl"


@dataclass
class TrainingLog:
    """One training: its per-epoch table, its loss chart, and notes on its log file."""

    name: str
    columns: list[str]
    rows: list[list[str]]
    chart: plots.Chart | None = None
    notes: list[str] = field(default_factory=list)


@dataclass
class TrainingSection:
    """Every training's log, and the validation mIoU of all of them in one chart."""

    logs: list[TrainingLog] = field(default_factory=list)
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


def _log(name: str, records: list[dict[str, Any]], charts: bool) -> TrainingLog:
    terms: list[str] = []
    for record in records:
        terms += [k for k in record.get("train") or {} if k not in terms]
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
    log = TrainingLog(name, ["epoch", *terms, "val mIoU", "lr", "seconds"], rows)
    if charts:
        series = {t: _series(records, lambda r, t=t: (r.get("train") or {}).get(t)) for t in terms}
        fig = plots.line_figure(
            series, title=f"{name}: loss terms per epoch", x_label="epoch", y_label="loss"
        )
        log.chart = plots.chart(fig, f"{name}: training loss terms per epoch (table below)")
    return log


def build_training(out: Path, results: BenchResults, *, charts: bool) -> TrainingSection:
    """The training section: one log per finished training of ``results``.

    Args:
        out: the bench output directory (logs under ``cache/train/<hash>/``).
        results: its results.
        charts: draw the charts (matplotlib is installed).

    Returns:
        The section (no logs when no training has finished).
    """
    section = TrainingSection()
    val: dict[str, list[tuple[float, float]]] = {}
    single_model = len({t.model for t in results.trainings}) == 1
    for t in results.trainings:
        name = f"{t.model} / {t.defense}"
        records, note = read_metrics(out / "cache" / "train" / t.train_hash / METRICS_LOG)
        log = _log(name, records, charts and bool(records))
        log.notes += [note] if note else []
        section.logs.append(log)
        if points := _series(records, lambda r: r.get("val_miou")):
            val[t.defense if single_model else name] = points
    if charts and val:
        fig = plots.line_figure(
            val, title="validation mIoU per epoch", x_label="epoch", y_label="val mIoU"
        )
        section.val_chart = plots.chart(fig, "validation mIoU per epoch of every training")
    return section
