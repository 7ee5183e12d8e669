"""Single runs to look at, outside the bench: what an attack does to the first images of a split.

:func:`~robustseg.inspection.attack_run.run_attack` (the library side of ``robustseg attack``)
evaluates a few images clean and attacked and writes the adversarial images, the amplified
perturbations, side-by-side panels and a ``summary.json``. It builds on
:mod:`robustseg.engine` (evaluation) and sits above it: nothing below imports this package.
"""

from robustseg.inspection.attack_run import AttackRun, run_attack

__all__ = ["AttackRun", "run_attack"]
