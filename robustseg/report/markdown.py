"""The bench matrices as text files: ``matrix.md`` (Markdown tables) and ``matrix.csv``."""

from __future__ import annotations

import csv
import io

from robustseg.bench.results import BenchResults, eps_label, format_value
from robustseg.report.best import marked_matrix
from robustseg.report.headline import headline

__all__ = ["matrix_csv", "matrix_markdown"]

#: The matrices of ``matrix.md``: ``(metric, title, lower is better)``.
_METRICS = (("miou", "mIoU", False), ("obstacle_as_free", "obstacle predicted free", True))


def matrix_csv(results: BenchResults) -> str:
    """Every mIoU matrix as CSV: ``model, attack, defense`` then one column per eps.

    Args:
        results: the bench results.

    Returns:
        The CSV text (values with 6 decimals, empty where a cell is missing).
    """
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["model", "attack", "defense", *[f"eps={e:g}" for e in results.eps]])
    for model in results.models:
        for attack in results.attacks:
            rows, _, values = results.matrix(model, attack)
            for defense, row in zip(rows, values, strict=True):
                writer.writerow(
                    [model, attack, defense, *["" if v is None else f"{v:.6f}" for v in row]]
                )
    return buffer.getvalue()


def _table(results: BenchResults, model: str, attack: str) -> list[str]:
    lines: list[str] = []
    for metric, title, lower in _METRICS:
        rows = marked_matrix(results, model, attack, metric, lower_is_better=lower)
        if metric != "miou" and all(v is None for _, cells in rows for v, _ in cells):
            continue  # no free-space class: no safety rates
        lines += ["", f"## {model} / {attack}: {title}", ""]
        lines.append("| " + " | ".join(["defense", *map(eps_label, results.eps)]) + " |")
        lines.append("|" + "|".join(["---"] + ["---:"] * len(results.eps)) + "|")
        for defense, cells in rows:
            texts = [f"**{format_value(v)}**" if best else format_value(v) for v, best in cells]
            lines.append(f"| {defense} | " + " | ".join(texts) + " |")
    return lines


def matrix_markdown(results: BenchResults) -> str:
    """The matrices as Markdown: defenses as rows, eps as columns, the best of a column bold.

    The headline (the most robust defense per model) comes first, then per model and attack
    the mIoU table and, for data with a free-space class, the obstacle-predicted-free rates;
    the sanity checks last.

    Args:
        results: the bench results.

    Returns:
        The Markdown text.
    """
    cfg = results.config
    lines = [
        "# robustseg bench results",
        "",
        f"Dataset `{cfg['dataset']}` ({cfg['test_split']} split), image size "
        f"{cfg['image_size']}, seed {cfg['seed']}, config hash `{results.config_hash}`.",
    ]
    if not results.complete:
        lines.append(f"\n**Partial run**: {len(results.missing)} cells missing.")
    lines += ["", *[headline(results, model) for model in results.models]]
    for model in results.models:
        for attack in results.attacks:
            lines += _table(results, model, attack)
    lines += ["", "## Sanity checks", ""]
    lines += [f"- {f.level}: {f.message}" for f in results.sanity]
    lines.append("")
    return "\n".join(lines)
