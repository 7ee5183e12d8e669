"""The report's headline: which defense is the most robust, and what it costs on clean data."""

from __future__ import annotations

import math

from robustseg.rundir.gallery import main_eps
from robustseg.rundir.records import WORST_CASE
from robustseg.rundir.results import BenchResults

__all__ = [
    "baseline_defense",
    "headline",
    "matrix_title",
    "robust_attack",
    "robust_label",
    "worst_of",
]

#: The defense name of the undefended model, the baseline of the headline.
BASELINE = "none"


def robust_attack(results: BenchResults) -> str | None:
    """The attack row of the robust matrix: ``worst-case`` when present, else the only attack."""
    attacks = results.attacks
    if WORST_CASE in attacks:
        return WORST_CASE
    return attacks[0] if attacks else None


def worst_of(results: BenchResults, model: str) -> list[str]:
    """The attacks the ``worst-case`` row of ``model`` is the worst case of.

    As its cells record them (``worst_of``); before a ``worst-case`` cell is finished, the
    listed attacks.
    """
    for cell in results.cells:
        if cell.model == model and cell.attack == WORST_CASE and cell.worst_of:
            return list(cell.worst_of)
    return [a for a in results.attacks if a != WORST_CASE]


def robust_label(results: BenchResults, model: str) -> str:
    """``"robust mIoU = worst case of pgd, segpgd, cospgd, sea"``: what the robust row means."""
    return "robust mIoU = worst case of " + ", ".join(worst_of(results, model))


def matrix_title(results: BenchResults, model: str, attack: str) -> str:
    """The title of an mIoU matrix: ``"segformer / pgd: mIoU"``; the ``worst-case`` row is
    labelled as the robust mIoU, with the attacks it is the worst case of."""
    what = robust_label(results, model) if attack == WORST_CASE else "mIoU"
    return f"{model} / {attack}: {what}"


def baseline_defense(results: BenchResults) -> str | None:
    """The label of the first undefended (``none``) defense of the grid, or ``None``."""
    for spec in results.config.get("defenses", []):
        if spec.get("name") == BASELINE:
            return str(spec.get("label") or spec["name"])
    return None


def _miou(results: BenchResults, model: str, defense: str, attack: str, eps: float) -> float | None:
    cell = results.cell(model, defense, attack, eps)
    if cell is None or math.isnan(cell.miou):
        return None
    return cell.miou


def _under(results: BenchResults, model: str, attack: str) -> str:
    if attack != WORST_CASE:
        return attack
    return "the worst case of " + ", ".join(worst_of(results, model))


def _clean(results: BenchResults, model: str, defense: str | None) -> float | None:
    """The clean (eps 0) mIoU of a defense, from whichever attack row holds it."""
    if defense is None:
        return None
    scores = (_miou(results, model, defense, a, 0.0) for a in results.attacks)
    return next((s for s in scores if s is not None), None)


def _cost(results: BenchResults, model: str, best: str, base: str | None) -> str:
    clean = _clean(results, model, best)
    if clean is None:
        return "its clean mIoU is not evaluated yet"
    base_clean = _clean(results, model, base)
    if base is None or base_clean is None:
        return f"with {clean:.3f} clean mIoU (no undefended `{BASELINE}` row to compare with)"
    cost = base_clean - clean
    if cost > 0:
        return f"for {cost:.3f} clean mIoU ({clean:.3f} clean, {base}: {base_clean:.3f})"
    return f"with no loss of clean mIoU ({clean:.3f} clean, {base}: {base_clean:.3f})"


def headline(results: BenchResults, model: str) -> str:
    """One sentence naming the most robust defense of ``model`` and its cost in clean mIoU.

    The most robust defense has the highest mIoU on the robust row (``worst-case`` when
    several attacks ran, else the attack) at the gallery's main eps (the eps closest to 0.01);
    its cost is the clean mIoU it gives up against the undefended ``none`` defense. When that
    defense failed a gradient-masking diagnostic, a warning saying so ends the sentence.

    Args:
        results: the bench results (finished or partial).
        model: a model label of the grid.

    Returns:
        The sentence, e.g. ``"On segformer, hidden-at is the most robust defense: it keeps
        0.789 mIoU at eps 0.01 under pgd (none: 0.726), for 0.006 clean mIoU (...)."``
    """
    attack, eps = robust_attack(results), main_eps(results.eps)
    if attack is None or eps is None:
        return f"On {model}, no attacked cell is in this grid (no eps > 0)."
    scores = {
        d: s for d in results.defenses if (s := _miou(results, model, d, attack, eps)) is not None
    }
    under = _under(results, model, attack)
    if not scores:
        return f"On {model}, no cell under {under} at eps {eps:g} is finished."
    best = max(scores, key=lambda d: scores[d])  # the first defense of the config on ties
    base = baseline_defense(results)
    where = f"at eps {eps:g} under {under}"
    if best == base:
        return (
            f"On {model}, the undefended {base} is the most robust: {scores[best]:.3f} mIoU "
            f"{where}; no defense of the grid beats it.{_doubt(results, model, best)}"
        )
    versus = f" ({base}: {scores[base]:.3f})" if base in scores else ""
    cost = _cost(results, model, best, base)
    return (
        f"On {model}, {best} is the most robust defense: it keeps {scores[best]:.3f} mIoU "
        f"{where}{versus}, {cost}.{_doubt(results, model, best)}"
    )


def _doubt(results: BenchResults, model: str, defense: str) -> str:
    """A warning appended to the headline when ``defense`` failed a gradient-masking check."""
    checks = [
        str(d.get("check"))
        for d in results.diagnostics
        if d.get("model") == model and d.get("defense") == defense and not d.get("passed", False)
    ]
    if not checks:
        return ""
    named = ", ".join(dict.fromkeys(checks))
    plural = "s" if len(set(checks)) > 1 else ""
    return (
        f" Warning: {defense} failed the {named} gradient-masking check{plural}, so this "
        "number may overstate its robustness."
    )
