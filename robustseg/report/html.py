"""``report.html``: one self-contained page of a bench run, rendered from a jinja2 template.

The page (``templates/report.html.j2`` with ``templates/report.css`` inlined) puts the
results first: the headline (the most robust defense per model, a warning box for a failed
gradient-masking diagnostic, the robust matrix labelled with the attacks it is the worst case
of, the dataset-level worst case of an attack that recorded one, and the mIoU-against-eps
curves), every attack's matrix and the heatmap, aAcc / mAcc / mean per-image mIoU, the
safety rates, one panel per further threat family (universal perturbations, patches with the
patch itself and scenes with it placed, corruptions with their bars), the gallery of worst-hit
test images, the sanity checks and diagnostics (a
warning box when one failed) and the training curves; the configuration, versions, machine
and timings come last, with, per ``onnx`` entry, where its gradients and scores come from
(:mod:`~robustseg.report.model_sources`). Charts are matplotlib SVG inlined in
the page, images are ``data:`` URIs: the file names no URL, needs no network and no
JavaScript, and can be moved, mailed or printed. Every value is autoescaped.
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
from pathlib import Path
from typing import Any

import jinja2

from robustseg._provenance import machine_line
from robustseg._version import __version__
from robustseg.report import plots
from robustseg.report._tables import MatrixTable, key_values, matrix_table
from robustseg.report.gallery import COLUMNS, build_gallery
from robustseg.report.headline import headline, robust_attack, robust_label
from robustseg.report.masking_panel import (
    DIAGNOSTIC_COLUMNS,
    diagnostic_rows,
    failed_diagnostics,
    warning_messages,
)
from robustseg.report.model_sources import model_sources
from robustseg.report.overview import defense_means, is_large, shape_line, worst_cells
from robustseg.report.scores import DATASET_LEVEL, EXTRA_SCORES, dataset_level_attacks, has_score
from robustseg.report.threat_panels import threat_panels
from robustseg.report.training_curves import build_training
from robustseg.rundir.labels import format_value
from robustseg.rundir.records import WORST_CASE, cell_key
from robustseg.rundir.results import BenchResults
from robustseg.validation import check_int

__all__ = ["NO_CHARTS", "render_html"]

#: The note shown in place of every chart when matplotlib is not installed.
NO_CHARTS = (
    "matplotlib is not installed, so this report has no charts and no colour scale "
    "(pip install 'robustseg[plot]'); every value is in the tables."
)


@functools.cache
def _environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.PackageLoader("robustseg.report", "templates"),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["g"] = lambda value: f"{value:g}"
    return env


def grid_charts(results: BenchResults) -> dict[str, tuple[plots.Chart, bytes]]:
    """The heatmap and the curves as inline charts and PNG bytes, by file name.

    Returns:
        ``{"heatmap.png": (chart, png), "curves.png": (chart, png)}``; empty when matplotlib
        is not installed or no cell is finished.
    """
    if not results.cells or not plots.available():
        return {}
    drawn = {}
    for name, draw, alt in _chart_kinds(results):
        fig = draw(results)
        chart = plots.chart(fig, f"{alt} (the values are in the tables)")
        fig.set_layout_engine("none")  # keep the layout of the SVG: not computed twice
        drawn[name] = (chart, plots.png_bytes(fig))
    return drawn


def _chart_kinds(results: BenchResults) -> list[tuple[str, Any, str]]:
    """``(file name, draw, alt text)`` of the two grid charts: per (model, attack), or for a
    large grid per model (:mod:`robustseg.report.plots_summary`)."""
    if not is_large(results):
        return [
            ("heatmap.png", plots.heatmap_figure, "heatmap of mIoU, defense by eps"),
            ("curves.png", plots.curves_figure, "mIoU against eps, one line per defense"),
        ]
    from robustseg.report import plots_summary

    return [
        (
            "heatmap.png",
            plots_summary.robust_heatmap_figure,
            "heatmap of the robust mIoU, defense by eps, one panel per model",
        ),
        (
            "curves.png",
            plots_summary.envelope_figure,
            "robust mIoU against eps, one line per defense and a band over the single "
            "attacks, one panel per model",
        ),
    ]


def _attack_names(results: BenchResults) -> str:
    return ", ".join(a for a in results.attacks if a != WORST_CASE)


def _missing(results: BenchResults) -> dict[str, Any]:
    keys = [
        cell_key(m, d, a, family, column)
        for family in results.families or ["lp"]
        for m in results.models
        for d in results.defenses
        for a in results.family_attacks(family)
        for column in results.columns(family)
    ]
    present = {c.key for c in results.cells}
    cells = [k for k in keys if k not in present]
    cells += [k for k in results.missing if k not in cells]
    done = {(t.model, t.defense) for t in results.trainings}
    trainings = [f"{m}/{d}" for m in results.models for d in results.defenses if (m, d) not in done]
    return {"total": len(keys), "cells": cells, "trainings": trainings}


def _eps_table(
    results: BenchResults, model: str, attack: str, what: str, colours: bool, **options: Any
) -> MatrixTable:
    """The defense-by-eps matrix of (model, attack), captioned ``"model / attack: what"``."""
    caption = f"{model} / {attack}: {what}; rows: defense, columns: eps"
    return matrix_table(results, model, attack, caption, colours=colours, **options)


def _dataset_level(results: BenchResults, model: str, colours: bool) -> list[Any]:
    """SEA's dataset-level worst case of each attack of ``model`` that recorded one."""
    what = f"{DATASET_LEVEL[1]} (per image, the run chosen greedily to lower the dataset mIoU most)"
    return [
        _eps_table(results, model, attack, what, colours, metric=DATASET_LEVEL[0])
        for attack in dataset_level_attacks(results, model)
    ]


def _headline(results: BenchResults, colours: bool) -> dict[str, Any]:
    attack = robust_attack(results)
    sentences = [headline(results, m) for m in results.models]
    warnings = failed_diagnostics(results)
    if attack is None:
        return {"sentences": sentences, "warnings": warnings, "tables": []}
    tables = []
    for model in results.models:
        what = (
            f"{robust_label(results, model)} (per image)"
            if attack == WORST_CASE
            else f"mIoU under {attack}"
        )
        caption = f"{model}: {what}; rows: defense, columns: eps (pixel space)"
        kind = "robust" if attack == WORST_CASE else "miou"
        tables.append(matrix_table(results, model, attack, caption, kind=kind, colours=colours))
        tables += _dataset_level(results, model, colours)
    return {"sentences": sentences, "warnings": warnings, "tables": tables}


def _scores(results: BenchResults, colours: bool) -> list[list[Any]]:
    """aAcc, mAcc and the mean per-image mIoU matrices, where the cells have them: one group
    (shown side by side) per model and attack."""
    groups = [
        [
            _eps_table(results, model, attack, title, colours, metric=metric)
            for metric, title in EXTRA_SCORES
            if has_score(results, metric, model, attack)
        ]
        for model in results.models
        for attack in results.attacks
    ]
    return [group for group in groups if group]


def _checks(results: BenchResults) -> dict[str, Any]:
    """The sanity findings, the warnings box and the diagnostics table of the page."""
    return {
        "warnings": warning_messages(results),
        "diagnostic_columns": [*DIAGNOSTIC_COLUMNS, "message"],
        "diagnostics": diagnostic_rows(results),
    }


def _matrices(results: BenchResults, colours: bool) -> list[Any]:
    if robust_attack(results) != WORST_CASE:
        return []  # the only attack's matrix is the headline's
    return [
        _eps_table(results, model, attack, "mIoU", colours)
        for model in results.models
        for attack in results.attacks
        if attack != WORST_CASE
    ]


def _safety(results: BenchResults, colours: bool) -> dict[str, Any]:
    has_rates = not results.cells or any(c.obstacle_as_free is not None for c in results.cells)
    rates = (
        ("obstacle_as_free", "obstacle predicted as free (fraction of obstacle pixels)"),
        ("free_as_obstacle", "free space predicted as obstacle (fraction of free pixels)"),
    )
    tables = [
        _eps_table(results, model, attack, what, colours, metric=metric, lower_is_better=True)
        for model in (results.models if has_rates else [])
        for attack in results.attacks
        for metric, what in rates
    ]
    return {"has_rates": has_rates, "tables": tables}


def _overview(results: BenchResults) -> dict[str, Any] | None:
    """The overview section of a large grid (``None`` for a smaller one): its shape, the
    mean per defense and the worst cells, as text."""
    if not is_large(results):
        return None
    means = defense_means(results)
    worst = [
        [c.key, format_value(c.miou), format_value(c.clean), format_value(c.drop)]
        for c in worst_cells(results)
    ]
    rows = [(d, [format_value(v) for v in values]) for d, values in means.rows]
    return {
        "shape": shape_line(results),
        "means": {"header": means.header, "rows": rows},
        "worst": worst,
    }


def _component(spec: dict[str, Any]) -> str:
    """``label: name(key=value, ...)`` of a component of the config."""
    args = ", ".join(f"{k}={json.dumps(v, default=str)}" for k, v in spec.get("args", {}).items())
    label = spec.get("label") or spec.get("name")
    named = f"{spec.get('name')}({args})" if args else str(spec.get("name"))
    return named if label == spec.get("name") else f"{label}: {named}"


def _config_rows(results: BenchResults) -> list[tuple[str, str]]:
    cfg = results.config
    rows: list[tuple[str, Any]] = [
        ("config hash", results.config_hash),
        *[(key, cfg.get(key)) for key in ("seed", "dataset", "dataset_args", "data_root")],
        ("image_size", cfg.get("image_size")),
        (
            "splits (train / val / test)",
            f"{cfg.get('train_split')} / {cfg.get('val_split') or '–'} / {cfg.get('test_split')}",
        ),
        (
            "max_train_items / max_test_items",
            f"{cfg.get('max_train_items')} / {cfg.get('max_test_items')}",
        ),
        *[
            (k, "\n".join(_component(c) for c in cfg.get(k, [])))
            for k in ("models", "defenses", "attacks")
        ],
        ("eps (pixel space)", cfg.get("eps")),
        *[(key, cfg.get(key)) for key in ("epochs", "train", "eval_batch_size", "device")],
    ]
    if "out" in cfg:
        rows.append(("out (when run)", cfg["out"]))
    return key_values(rows)


def _computed_on_rows(results: BenchResults) -> list[tuple[str, str]]:
    """``(what, where)`` per machine that computed trainings or cells, when one is not the
    machine that assembled the results (nothing for a plain run on one machine)."""
    if all(entry["machine"] == results.machine for entry in results.computed_on):
        return []
    return [
        (f"{entry['trainings']} trainings, {entry['cells']} cells", machine_line(entry["machine"]))
        for entry in results.computed_on
    ]


def _timing_rows(results: BenchResults) -> list[tuple[str, str]]:
    rows = [
        (f"{key}, this call (s)", f"{value:.1f}")
        for key, value in results.seconds.items()
        if isinstance(value, (int, float))
    ] or [("total (s)", "not recorded yet")]
    # A resumed call takes its trainings and cells from the cache: show what they cost then.
    evaluated = {c.cell_hash: c.seconds for c in results.cells if c.attack != WORST_CASE}
    rows.append(
        ("all trainings, as recorded (s)", f"{sum(t.seconds for t in results.trainings):.1f}")
    )
    rows.append(("all evaluations, as recorded (s)", f"{sum(evaluated.values()):.1f}"))
    return rows


def _run(results: BenchResults) -> dict[str, Any]:
    trainings = [
        [
            f"{t.model} / {t.defense}",
            str(t.epochs),
            f"{t.seconds:.1f}",
            "–" if t.best_val_miou is None else f"{t.best_val_miou:.3f}",
            t.checkpoint,
        ]
        for t in results.trainings
    ]
    return {
        "config": _config_rows(results),
        "versions": key_values(sorted(results.versions.items())) or [("–", "–")],
        "machine": key_values(results.machine.items()) or [("–", "not recorded")],
        "computed_on": _computed_on_rows(results),
        "timings": _timing_rows(results),
        "trainings": trainings,
        "sources": model_sources(results),
    }


def render_html(
    results: BenchResults,
    out: Path,
    *,
    gallery_size: int | None = None,
    charts: dict[str, plots.Chart] | None = None,
) -> str:
    """The report of a bench run as one HTML document.

    Args:
        results: the bench results (finished or partial).
        out: the bench output directory; its cache holds the galleries and training logs
            (nothing is recomputed).
        gallery_size: at most this many images per defense in the gallery (0: no gallery;
            ``None``: all that are cached).
        charts: the heatmap and curves charts by file name, when already drawn
            (:func:`grid_charts`); drawn here otherwise.

    Returns:
        The HTML text.

    Raises:
        ConfigError: ``gallery_size`` is not an int >= 0.
    """
    size = 1 << 30 if gallery_size is None else check_int("gallery_size", gallery_size, minimum=0)
    drawing = plots.available()
    if charts is None:
        charts = {name: chart for name, (chart, _) in grid_charts(results).items()}
    missing = _missing(results)
    context = {
        "version": __version__,
        "generated": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "results": results,
        "config": results.config,
        "attack_names": _attack_names(results),
        "missing": missing,
        "complete": not missing["cells"] and not missing["trainings"],
        "drawing": drawing,
        "no_charts": NO_CHARTS,
        "scale_gradient": plots.scale_gradient() if drawing else "",
        "charts": charts,
        "headline": _headline(results, drawing),
        "matrices": _matrices(results, drawing),
        "scores": _scores(results, drawing),
        "checks": _checks(results),
        "safety": _safety(results, drawing),
        "threats": threat_panels(results, Path(out), colours=drawing),
        "gallery": build_gallery(Path(out), results, size=size),
        "gallery_columns": COLUMNS,
        "training": build_training(Path(out), results, charts=drawing),
        "run": _run(results),
        "overview": _overview(results),
    }
    return _environment().get_template("report.html.j2").render(context)
