"""Sanity checks printed with every bench report.

1. mIoU should not rise with eps (a larger ball contains the smaller one, so a working attack
   can only do better): a rise beyond ``tolerance`` is flagged.
2. An iterative attack (PGD, SegPGD, ...) should not be weaker than a single-step one
   (FGSM) at the same eps. The iterations of an attack are what its entry declares
   (:meth:`~robustseg.attacks.Attack.iterations_per_image`).
3. Possible gradient masking: a defense whose mIoU under the strongest attack is far above
   its mIoU under a weaker one, or whose mIoU hardly moves at the largest eps while the
   undefended model collapses.
"""

from __future__ import annotations

import itertools
from typing import Any

from robustseg.attacks.traits import iterations_per_image
from robustseg.errors import UnknownNameError
from robustseg.rundir.records import WORST_CASE, SanityFinding
from robustseg.rundir.results import BenchResults

__all__ = ["run_sanity_checks"]

TOLERANCE = 0.01  # mIoU points treated as noise
MASKING_GAP = 0.05  # a weaker attack beating a stronger one by more than this is flagged


def iterations(spec: dict[str, Any]) -> int | None:
    """The iterations an attack of results.json's config spends per image, as its entry
    declares (:func:`~robustseg.attacks.traits.iterations_per_image`); ``None`` when it
    does not say or is no longer registered (it is then left out of the comparisons)."""
    try:
        return iterations_per_image(spec["name"], spec.get("args", {}))
    except UnknownNameError:
        return None


def run_sanity_checks(results: BenchResults) -> list[SanityFinding]:
    """Run the checks on the cells present (missing cells are skipped)."""
    findings: list[SanityFinding] = []
    attack_specs = {a["label"]: a for a in results.config["attacks"]}
    eps_list = results.eps
    for model in results.models:
        for defense in results.defenses:
            for attack in results.attacks:
                series = [(e, results.cell(model, defense, attack, e)) for e in eps_list]
                present = [(e, c.miou) for e, c in series if c is not None]
                for (e0, m0), (e1, m1) in itertools.pairwise(present):
                    if m1 > m0 + TOLERANCE:
                        findings.append(
                            SanityFinding(
                                "warning",
                                "monotone-in-eps",
                                f"{model}/{defense}/{attack}: mIoU rises from {m0:.3f} at eps "
                                f"{e0:g} to {m1:.3f} at eps {e1:g}; the attack is not finding the "
                                "worst case (too few steps or restarts, or gradient masking)",
                            )
                        )
            for eps in eps_list[1:]:
                findings += _weaker_than_weak(results, model, defense, eps, attack_specs)
        findings.extend(_flat_curves(results, model))
    if not any(f.level == "warning" for f in findings):
        findings.append(
            SanityFinding(
                "ok",
                "all",
                "mIoU does not rise with eps; iterative attacks are at least as strong as "
                "single-step ones; no sign of gradient masking",
            )
        )
    return findings


def _weaker_than_weak(
    results: BenchResults,
    model: str,
    defense: str,
    eps: float,
    attack_specs: dict[str, dict[str, Any]],
) -> list[SanityFinding]:
    """Flag an attack with more iterations that leaves a higher mIoU than one with fewer
    (attacks that do not declare their iterations are left out)."""
    findings: list[SanityFinding] = []
    counts = {a: n for a, spec in attack_specs.items() if (n := iterations(spec)) is not None}
    cells = {a: cell for a in counts if (cell := results.cell(model, defense, a, eps)) is not None}
    for weak, weak_cell in cells.items():
        for strong, strong_cell in cells.items():
            steps = counts[strong]
            if counts[weak] >= steps:
                continue
            gap = strong_cell.miou - weak_cell.miou
            if gap > MASKING_GAP:
                findings.append(
                    SanityFinding(
                        "warning",
                        "gradient-masking",
                        f"{model}/{defense} at eps {eps:g}: {strong} "
                        f"({steps} steps) leaves mIoU "
                        f"{strong_cell.miou:.3f}, far above {weak_cell.miou:.3f} "
                        f"under the weaker {weak}; possible gradient masking",
                    )
                )
            elif gap > TOLERANCE and counts[weak] == 1:
                findings.append(
                    SanityFinding(
                        "warning",
                        "pgd-vs-fgsm",
                        f"{model}/{defense} at eps {eps:g}: {strong} is weaker than the "
                        f"single-step {weak} ({strong_cell.miou:.3f} > {weak_cell.miou:.3f})",
                    )
                )
    return findings


def _flat_curves(results: BenchResults, model: str) -> list[SanityFinding]:
    """Flag defenses that barely move at the largest eps while ``none`` collapses."""
    findings: list[SanityFinding] = []
    if "none" not in results.defenses or len(results.eps) < 2 or results.eps[0] != 0:
        return findings
    top = results.eps[-1]
    for attack in results.attacks:
        if attack == WORST_CASE:
            continue
        base_clean = results.cell(model, "none", attack, 0.0)
        base_top = results.cell(model, "none", attack, top)
        if base_clean is None or base_top is None or base_clean.miou - base_top.miou < 0.2:
            continue
        for defense in results.defenses:
            clean = results.cell(model, defense, attack, 0.0)
            worst = results.cell(model, defense, attack, top)
            if defense == "none" or clean is None or worst is None:
                continue
            if clean.miou - worst.miou < TOLERANCE:
                findings.append(
                    SanityFinding(
                        "warning",
                        "gradient-masking",
                        f"{model}/{defense}: mIoU under {attack} at eps {top:g} "
                        f"({worst.miou:.3f}) is as high as clean ({clean.miou:.3f}) while the "
                        "undefended model collapses; check with stronger or gradient-free attacks",
                    )
                )
    return findings
