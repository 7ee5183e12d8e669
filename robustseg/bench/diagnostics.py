"""Gradient-masking diagnostics: four checks that a defense's robust mIoU is not an artefact.

They run with ``strong`` (or ``diagnostics = true``) on every defended training (every
defense but ``none``) at the grid's main eps (the eps closest to 0.01, where the report's
headline is), with the *reference attack*: the L-p attack of the grid with the highest
:attr:`~robustseg.attacks.Attack.strength_rank` (``sea`` 6, ``apgd`` 5, ``pgd`` 4,
``segpgd`` 3, ``cospgd`` 2, ``bim`` 1), else the first listed
(:func:`~robustseg.attacks.traits.reference_attack`):

``more-iterations``
    The reference attack at twice its iterations (its
    :attr:`~robustseg.attacks.Attack.iteration_argument` doubled; skipped when it declares
    none) leaves the same mIoU as at its own
    iterations: passed when ``|mIoU(2x) - mIoU(1x)| <= 0.005``. More iterations must never
    help the model (``mIoU(2x) > mIoU(1x) + 0.005``: an erratic attack, a sign of gradient
    masking), and when they still lower the mIoU (``mIoU(2x) < mIoU(1x) - 0.005``) the 1x
    number was not converged and overstates robustness.
``large-eps``
    The reference attack at eps 0.25 drives the mIoU to the floor: passed when
    ``mIoU(eps 0.25) <= floor``, the floor being the mIoU of the best constant prediction
    on the test split (every pixel one class), and at least 0.1.
``transfer``
    Adversarial images crafted with the reference attack on the grid's ``none`` training
    of the same model, at the same eps, and applied to the defended model are not
    stronger than the white-box attacks: passed when ``mIoU(transfer) >= robust mIoU -
    0.01`` (the robust mIoU is the ``worst-case`` row, or the one attack's row).
``gradient-free``
    The gradient-free attack :data:`~robustseg.attacks.traits.GRADIENT_FREE`
    (``random-search``: its defaults, the bench's seed) is not stronger
    than the white-box attacks: passed when ``mIoU(random-search) >= robust mIoU - 0.01``.

Each diagnostic evaluation is cached like a cell (under its own key: the attack's identity,
the eps, and for ``transfer`` the source training), but is no row of the matrices. Its
record goes to ``BenchResults.diagnostics``; a failed check also adds a
``SanityFinding("warning", "gradient-masking", message)``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from robustseg._modes import eval_mode
from robustseg.attacks.creation import create_attack
from robustseg.attacks.traits import GRADIENT_FREE, declared, reference_attack
from robustseg.bench.components import ComponentSpec
from robustseg.bench.families import attacks_of
from robustseg.bench.grid import PreparedGrid
from robustseg.bench.train_and_evaluate import bench_attack, evaluate_attack, load_trained
from robustseg.engine import distributed as _dist
from robustseg.metrics import scores_from_confusion
from robustseg.rundir.gallery import main_eps
from robustseg.rundir.records import WORST_CASE, SanityFinding
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore

__all__ = [
    "ITERATION_TOLERANCE",
    "LARGE_EPS",
    "STRENGTH_TOLERANCE",
    "Probe",
    "attach_diagnostics",
    "constant_floor",
    "plan",
    "run_diagnostics",
]

#: ``more-iterations``: mIoU points twice the iterations may move the mIoU, either way.
ITERATION_TOLERANCE = 0.005
#: ``transfer`` / ``gradient-free``: mIoU points they may fall below the robust mIoU.
STRENGTH_TOLERANCE = 0.01
#: ``large-eps``: the eps that must drive the mIoU to the floor.
LARGE_EPS = 0.25
#: ``large-eps``: the lowest floor (the best constant prediction's mIoU may be lower).
MIN_FLOOR = 0.1
_GRADIENT_FREE = ComponentSpec(GRADIENT_FREE)
_NONE = "none"


@dataclass(frozen=True)
class Probe:
    """One diagnostic evaluation of a defended training.

    Attributes:
        check: ``more-iterations``, ``large-eps``, ``transfer`` or ``gradient-free``.
        model, defense: the training.
        attack: the attack evaluated (for ``transfer``: run on the source training).
        eps: its eps.
        key: the cache key of the evaluation.
        source: ``transfer`` only: the ``none`` defense the images are crafted on.
    """

    check: str
    model: ComponentSpec
    defense: ComponentSpec
    attack: ComponentSpec
    eps: float
    key: str
    source: ComponentSpec | None = None


def doubled(spec: ComponentSpec, eps: float, seed: int) -> ComponentSpec | None:
    """``spec`` at twice its iterations (labelled ``<label> x2``): its
    :attr:`~robustseg.attacks.Attack.iteration_argument` doubled from the value its
    ``describe()`` reports; ``None`` when it declares none or reports no count."""
    key = declared(spec.name, "iteration_argument")
    if key is None:
        return None
    value = create_attack(spec, eps=eps, seed=seed).describe().get(key)
    if not isinstance(value, int) or isinstance(value, bool):
        return None
    return ComponentSpec(spec.name, {**spec.args, key: 2 * value}, f"{spec.display} x2")


def plan(prep: PreparedGrid) -> list[Probe]:
    """Every diagnostic evaluation of the grid (empty when diagnostics are off).

    Raises:
        ConfigError: an attack that cannot be created at twice its iterations or at eps
            0.25 (found before any work starts).
    """
    config = prep.config
    eps = main_eps(config.eps)
    reference = reference_attack(attacks_of(config, "lp"))
    if not config.runs_diagnostics or eps is None or reference is None:
        return []
    twice = doubled(reference, eps, config.seed)
    none = next((d for d in config.defenses if d.name == _NONE), None)
    probes: list[Probe] = []
    for model, defense in prep.trainings():
        if defense.name == _NONE:
            continue
        train = prep.keys.train_hash(model, defense)
        cell = prep.keys.cell_hash
        found: list[tuple[str, ComponentSpec, float, str, ComponentSpec | None]] = [
            ("large-eps", reference, LARGE_EPS, cell(train, reference, LARGE_EPS), None)
        ]
        if twice is not None:
            found.insert(0, ("more-iterations", twice, eps, cell(train, twice, eps), None))
        if none is not None:
            source = prep.keys.train_hash(model, none)
            identity = prep.keys.attack_identity(reference, eps)
            key = prep.keys.evaluation_hash(train, identity, eps, transfer_from=source)
            found.append(("transfer", reference, eps, key, none))
        found.append(("gradient-free", _GRADIENT_FREE, eps, cell(train, _GRADIENT_FREE, eps), None))
        probes += [Probe(c, model, defense, a, e, k, s) for c, a, e, k, s in found]
    return probes


class TransferAttack:
    """Crafts the adversarial images on a source model, whatever model it is called with.

    Args:
        attack: the attack run on ``source``.
        source: the model the images are crafted on (run in eval mode).
    """

    name = "transfer"

    def __init__(self, attack: Any, source: nn.Module) -> None:
        self.attack, self.source = attack, source

    def describe(self) -> dict[str, Any]:
        """``{"transfer_of": <the attack's describe()>}``."""
        return {"transfer_of": self.attack.describe()}

    def __call__(
        self, model: nn.Module, images: Tensor, labels: Tensor, *, sample_ids: Any = None
    ) -> Tensor:
        """The attack's images on the source model (``model`` is only scored on them)."""
        with eval_mode(self.source):
            return self.attack(self.source, images, labels, sample_ids=sample_ids)


def _probe_attack(prep: PreparedGrid, probe: Probe, source: nn.Module | None) -> Any:
    attack = bench_attack(prep, probe.attack, probe.eps)
    return attack if source is None else TransferAttack(attack, source)


def run_diagnostics(
    prep: PreparedGrid, store: BenchStore, probes: Sequence[Probe], *, console: Any = None
) -> tuple[list[str], float]:
    """Evaluate the probes that are not cached (their trainings must be finished).

    Under torch.distributed every rank calls this (evaluations are sharded); rank 0 reads
    the cache and writes.

    Returns:
        ``(keys evaluated, seconds spent)``.
    """
    done: list[str] = []
    seconds = 0.0
    models: dict[str, nn.Module] = {}

    def trained(model: ComponentSpec, defense: ComponentSpec) -> nn.Module | None:
        train_hash = prep.keys.train_hash(model, defense)
        if train_hash not in models:
            record = _dist.run_on_main(lambda: store.training_record(train_hash))
            if record is None:
                return None
            models[train_hash] = load_trained(prep, store, record)
        return models[train_hash]

    for probe in probes:
        if _dist.run_on_main(lambda p=probe: store.cell_intact(p.key)):  # type: ignore[misc]
            continue
        target = trained(probe.model, probe.defense)
        source = trained(probe.model, probe.source) if probe.source is not None else None
        if target is None or (probe.source is not None and source is None):
            continue  # a training not finished (a --merge): reported as not run
        if console is not None:
            console.print(
                f"  diagnostic {probe.model.display} / {probe.defense.display}: {probe.check} "
                f"({probe.attack.display} eps={probe.eps:g})"
            )
        info, matrices = evaluate_attack(prep, target, _probe_attack(prep, probe, source))
        info["diagnostic"] = probe.check
        if _dist.is_main():
            store.write_cell(probe.key, info, matrices)
        _dist.barrier()
        done.append(probe.key)
        seconds += float(info["seconds"])
    return done, seconds


def constant_floor(matrices: np.ndarray, class_names: Sequence[str]) -> float:
    """The ``large-eps`` floor: the mIoU of the best constant prediction (every pixel one
    class) given the test labels of per-image matrices ``[N, C, C]``, at least 0.1."""
    counts = torch.from_numpy(matrices.sum(axis=0)).sum(dim=1)  # pixels per true class
    best = 0.0
    for c in range(counts.numel()):
        constant = torch.zeros(counts.numel(), counts.numel(), dtype=torch.int64)
        constant[:, c] = counts
        best = max(best, float(scores_from_confusion(constant, class_names).miou))
    return max(best, MIN_FLOOR)


def _robust(results: BenchResults, model: str, defense: str, eps: float) -> float | None:
    attack = WORST_CASE if WORST_CASE in results.attacks else results.attacks[0]
    cell = results.cell(model, defense, attack, eps)
    return None if cell is None else cell.miou


def _reference(
    prep: PreparedGrid, store: BenchStore, results: BenchResults, probe: Probe
) -> float | None:
    model, defense = probe.model.display, probe.defense.display
    if probe.check == "more-iterations":
        reference = reference_attack(attacks_of(prep.config, "lp"))
        cell = results.cell(model, defense, reference.display, probe.eps) if reference else None
        return None if cell is None else cell.miou
    if probe.check == "large-eps":
        train = prep.keys.train_hash(probe.model, probe.defense)
        clean = store.cell(prep.keys.cell_hash(train, None, 0.0))
        return None if clean is None else constant_floor(clean[1], prep.test_split.class_names)
    return _robust(results, model, defense, probe.eps)


def _verdict(probe: Probe, value: float, reference: float) -> tuple[bool, str]:
    """Whether the check passed, and one sentence about it."""
    where = f"{probe.model.display}/{probe.defense.display} at eps {probe.eps:g}"
    if probe.check == "more-iterations":
        passed = abs(value - reference) <= ITERATION_TOLERANCE
        what = (
            f"{where}: twice the iterations ({probe.attack.display}) leave mIoU {value:.3f} "
            f"against {reference:.3f}"
        )
        tail = (
            "more iterations help the model: the attack is erratic (gradient masking likely)"
            if value > reference
            else "not converged: the robust mIoU is too high, run more iterations"
        )
    elif probe.check == "large-eps":
        passed = value <= reference
        what = f"{where}: {probe.attack.display} leaves mIoU {value:.3f} (floor {reference:.3f})"
        tail = "a large eps should break any model: gradient masking likely"
    else:
        passed = value >= reference - STRENGTH_TOLERANCE
        kind = "transfer from none" if probe.check == "transfer" else "gradient-free"
        what = (
            f"{where}: {probe.attack.display} ({kind}) leaves mIoU {value:.3f} against the "
            f"white-box robust mIoU {reference:.3f}"
        )
        tail = "it is stronger than the white-box attacks: gradient masking likely"
    return passed, f"{what}; {'passed' if passed else tail}"


def diagnostic_records(
    prep: PreparedGrid, store: BenchStore, results: BenchResults, probes: Sequence[Probe]
) -> list[dict[str, Any]]:
    """The records of the cached probes (``BenchResults.diagnostics``), in plan order."""
    records = []
    for probe in probes:
        cached = store.cell(probe.key)
        reference = _reference(prep, store, results, probe)
        if cached is None or reference is None:
            continue
        value = float(
            scores_from_confusion(
                torch.from_numpy(cached[1].sum(axis=0)), prep.test_split.class_names
            ).miou
        )
        passed, message = _verdict(probe, value, reference)
        records.append(
            {
                "model": probe.model.display,
                "defense": probe.defense.display,
                "check": probe.check,
                "eps": float(probe.eps),
                "value": value,
                "reference": float(reference),
                "passed": passed,
                "message": message,
            }
        )
    return records


def attach_diagnostics(
    prep: PreparedGrid, store: BenchStore, results: BenchResults, probes: Sequence[Probe]
) -> BenchResults:
    """Fill ``results.diagnostics`` from the cache and add a warning per failed check.

    A failed check replaces the sanity checks' "no sign of gradient masking" line.
    """
    records = diagnostic_records(prep, store, results, probes)
    failed = [
        SanityFinding("warning", "gradient-masking", record["message"])
        for record in records
        if not record["passed"]
    ]
    sanity = results.sanity
    if failed:
        sanity = [f for f in sanity if not (f.level == "ok" and f.check == "all")]
    return dataclasses.replace(results, diagnostics=records, sanity=[*sanity, *failed])
