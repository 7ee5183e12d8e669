"""Gradient-masking diagnostics on real tiny models: a model whose input rounding has a zero
gradient trips them, the same network without the rounding does not."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from bench_helpers import tiny_config

from robustseg.attacks.traits import reference_attack
from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.bench.diagnostics import (
    LARGE_EPS,
    TransferAttack,
    constant_floor,
    doubled,
    plan,
)
from robustseg.bench.grid import prepare
from robustseg.bench.train_and_evaluate import bench_attack, evaluate_attack, load_trained
from robustseg.metrics import scores_from_confusion
from robustseg.rundir.records import DIAGNOSTIC_CHECKS
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore

QUANTISED = ComponentSpec("factory", {"factory": "masking_models:quantised"}, "quantised")
PLAIN = ComponentSpec("factory", {"factory": "masking_models:plain"}, "plain")


def masking_config(out: Path, **changes: object) -> BenchConfig:
    config = tiny_config(
        out,
        models=(QUANTISED, PLAIN),
        attacks=(ComponentSpec("pgd", {"steps": 5}),),
        eps=(0.0, 0.03),
        diagnostics=True,
        max_train_items=32,
        max_test_items=8,
        epochs=4,
        dataset_args={"num_items": 32},
        train={"batch_size": 8, "lr": 0.1},
        eval_batch_size=8,
    )
    return replace(config, **changes)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def masked(tmp_path_factory: pytest.TempPathFactory) -> tuple[BenchConfig, BenchResults]:
    config = masking_config(tmp_path_factory.mktemp("masking") / "out")
    return config, run_bench(config, progress=False)


def by_check(results: BenchResults, model: str) -> dict[str, dict]:
    return {d["check"]: d for d in results.diagnostics if d["model"] == model}


@pytest.mark.slow
def test_diagnostics_fire_on_a_gradient_masking_model(
    masked: tuple[BenchConfig, BenchResults],
) -> None:
    _, results = masked
    checks = by_check(results, "quantised")
    assert set(checks) == set(DIAGNOSTIC_CHECKS)
    assert {d["defense"] for d in results.diagnostics} == {"at"}  # defended trainings only
    # No gradient: PGD stays at its random start, so a huge eps hardly hurts and a
    # gradient-free search does better than the white-box attack.
    assert not checks["large-eps"]["passed"] and checks["large-eps"]["eps"] == LARGE_EPS
    assert checks["large-eps"]["value"] > checks["large-eps"]["reference"]
    free = checks["gradient-free"]
    assert not free["passed"] and free["value"] < free["reference"] - 0.01
    assert "random-search" in free["message"] and "gradient masking" in free["message"]
    # Twice the iterations of a zero gradient change nothing: that check cannot tell.
    assert checks["more-iterations"]["passed"]
    warnings = [s.message for s in results.sanity if s.check == "gradient-masking"]
    assert checks["large-eps"]["message"] in warnings and free["message"] in warnings
    assert not any(s.level == "ok" and s.check == "all" for s in results.sanity)


@pytest.mark.slow
def test_diagnostics_stay_quiet_on_the_normal_model(
    masked: tuple[BenchConfig, BenchResults],
) -> None:
    _, results = masked
    checks = by_check(results, "plain")
    assert set(checks) == set(DIAGNOSTIC_CHECKS)
    assert all(d["passed"] for d in checks.values()), [d["message"] for d in checks.values()]
    assert not any("plain/" in s.message for s in results.sanity if s.level == "warning")


@pytest.mark.slow
def test_diagnostics_are_in_results_json_and_cached(
    masked: tuple[BenchConfig, BenchResults],
) -> None:
    config, results = masked
    doc = json.loads((config.out / "results.json").read_text())
    assert doc["diagnostics"] == results.diagnostics
    record = doc["diagnostics"][0]
    assert set(record) == {
        "model", "defense", "check", "eps", "value", "reference", "passed", "message"
    }  # fmt: skip
    prep = prepare(config)
    store = BenchStore(config.out)
    probes = plan(prep)
    assert len(probes) == 2 * 4 and all(store.has_cell(p.key) for p in probes)
    # No diagnostic is a row of the matrices.
    assert {c.attack for c in results.cells} == {"pgd"}
    # A rerun computes nothing and gives the same records.
    cells = sorted((config.out / "cache" / "cells").glob("*.json"))
    stamps = [p.stat().st_mtime_ns for p in cells]
    again = run_bench(config, progress=False)
    assert again.diagnostics == results.diagnostics
    assert [p.stat().st_mtime_ns for p in cells] == stamps
    assert sorted((config.out / "cache" / "cells").glob("*.json")) == cells


@pytest.mark.slow
def test_transfer_from_a_normal_model_beats_a_masked_white_box(
    masked: tuple[BenchConfig, BenchResults],
) -> None:
    """The transfer check's evaluation: images crafted on a model with gradients fool the
    masking model more than its own (zero) gradients do."""
    config, _ = masked
    prep = prepare(config)
    store = BenchStore(config.out)
    none, at = config.defenses

    def trained(model: ComponentSpec, defense: ComponentSpec) -> torch.nn.Module:
        record = store.training_record(prep.keys.train_hash(model, defense))
        return load_trained(prep, store, record)

    source, target = trained(PLAIN, none), trained(QUANTISED, at)
    pgd = ComponentSpec("pgd", {"steps": 5})

    def miou(attack: object) -> float:
        matrices = torch.from_numpy(evaluate_attack(prep, target, attack)[1].sum(axis=0))
        return scores_from_confusion(matrices, prep.test_split.class_names).miou

    white_box = miou(bench_attack(prep, pgd, 0.03))
    transfer = TransferAttack(bench_attack(prep, pgd, 0.03), source)
    assert transfer.describe()["transfer_of"]["name"] == "pgd"
    assert miou(transfer) < white_box - 0.01


@pytest.mark.slow
def test_more_iterations_fire_when_the_attack_is_not_converged(
    masked: tuple[BenchConfig, BenchResults], tmp_path: Path
) -> None:
    """One PGD step of eps/3 from the image is far from converged: two steps get further."""
    trained, _ = masked
    config = replace(
        trained,
        out=tmp_path / "out",
        models=(PLAIN,),
        attacks=(ComponentSpec("pgd", {"steps": 1, "alpha": 0.01, "random_start": False}),),
    )
    shutil.copytree(trained.out / "cache" / "train", config.out / "cache" / "train")
    shutil.copy(trained.out / "cache" / "format.json", config.out / "cache" / "format.json")
    results = run_bench(config, progress=False)  # the trainings come from the cache
    check = by_check(results, "plain")["more-iterations"]
    assert not check["passed"] and check["value"] < check["reference"] - 0.005, check
    assert "not converged" in check["message"]


def test_reference_attack_and_doubling() -> None:
    specs = [ComponentSpec("fgsm"), ComponentSpec("pgd", {"steps": 4}), ComponentSpec("sea")]
    assert reference_attack(specs).name == "sea"
    assert reference_attack(specs[:2]).name == "pgd"
    assert reference_attack(specs[:1]).name == "fgsm"  # no iterative attack: the first
    twice = doubled(specs[1], 0.01, 0)
    assert twice is not None and twice.args == {"steps": 8} and twice.display == "pgd x2"
    assert doubled(ComponentSpec("sea"), 0.01, 0).args == {"steps": 600}  # its default 300
    assert doubled(specs[0], 0.01, 0) is None  # fgsm has no iterations


def test_constant_floor_is_the_best_constant_prediction() -> None:
    # 2 classes, 30 pixels of class 0 and 10 of class 1: all-0 has IoU 30/40 and 0.
    matrices = np.array([[[20, 5], [3, 2]], [[5, 0], [0, 5]]])
    assert constant_floor(matrices, ("a", "b")) == pytest.approx(0.375)
    # Many classes: the floor is at least 0.1.
    many = np.diag([10] * 8)[None]
    assert constant_floor(many, tuple("abcdefgh")) == 0.1


def test_diagnostics_are_off_by_default_and_follow_strong(tmp_path: Path) -> None:
    assert not BenchConfig().runs_diagnostics
    assert BenchConfig(strong=True).runs_diagnostics
    assert not BenchConfig(strong=True, diagnostics=False).runs_diagnostics
    assert BenchConfig(diagnostics="yes").runs_diagnostics  # type: ignore[arg-type]
    assert plan(prepare(tiny_config(tmp_path / "o"))) == []


def test_more_iterations_that_help_the_model_are_flagged_too() -> None:
    """Twice the iterations must leave the same mIoU: higher means an erratic attack."""
    from robustseg.bench.diagnostics import Probe, _verdict

    spec = ComponentSpec("pgd", {"steps": 4})
    probe = Probe(
        "more-iterations", ComponentSpec("segformer"), ComponentSpec("at"), spec, 0.01, "k"
    )
    assert _verdict(probe, 0.502, 0.500)[0]
    helped, message = _verdict(probe, 0.520, 0.500)
    assert not helped and "help the model" in message
    lowered, message = _verdict(probe, 0.480, 0.500)
    assert not lowered and "not converged" in message
