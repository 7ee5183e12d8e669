"""The ``as-is`` defense in the bench: the given model is the row, untrained, cached like any."""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from bench_helpers import tiny_config

from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.bench.grid import prepare
from robustseg.engine import build_model, load_model


def _config(out: Path, **changes: object) -> BenchConfig:
    return tiny_config(
        out,
        **{
            "max_test_items": 4,
            "defenses": (ComponentSpec("as-is"), ComponentSpec("none")),
            "attacks": (ComponentSpec("pgd", {"steps": 2}),),
            "eps": (0.0, 0.02),
            "eval_batch_size": 4,
            **changes,
        },
    )  # type: ignore[arg-type]


def test_as_is_row_is_the_given_model_and_is_cached(tmp_path: Path) -> None:
    config = _config(tmp_path / "out")
    results = run_bench(config, progress=False)
    record = next(t for t in results.trainings if t.defense == "as-is")
    assert record.epochs == 0
    saved, _ = load_model(config.out / record.checkpoint)
    given = build_model("segformer", num_classes=2, seed=config.seed, variant="tiny")
    for name, value in given.state_dict().items():
        assert torch.equal(saved.state_dict()[name], value), name
    rows, _, values = results.matrix("segformer", "pgd")
    assert "as-is" in rows and all(v == v for v in values[rows.index("as-is")])  # no NaN
    # A rerun computes nothing, and the untrained row ignores the training settings.
    changed = replace(config, train={"batch_size": 4, "lr": 0.01})
    again = run_bench(changed, progress=False, overwrite=True)
    as_is = [c for c in again.cells if c.defense == "as-is"]
    assert as_is and {c.cell_hash for c in as_is} <= {c.cell_hash for c in results.cells}


def test_training_settings_do_not_key_an_untrained_row(tmp_path: Path) -> None:
    first = prepare(_config(tmp_path / "a"))
    second = prepare(_config(tmp_path / "b", epochs=3, train={"batch_size": 2, "lr": 0.5}))
    model, as_is, none = first.config.models[0], *first.config.defenses
    assert first.keys.train_hash(model, as_is) == second.keys.train_hash(model, as_is)
    assert first.keys.train_hash(model, none) != second.keys.train_hash(model, none)


def test_train_settings_are_said_to_be_unused_by_as_is_rows(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """`as-is` with [train] settings (freeze) ran without a word that they do nothing there."""
    with caplog.at_level(logging.WARNING):
        prepare(_config(tmp_path / "out", train={"batch_size": 4, "freeze": ["encoder.stage1"]}))
    assert "the [train] settings batch_size, freeze are unused by the as-is row(s)" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        prepare(_config(tmp_path / "out", defenses=(ComponentSpec("none"),)))
    assert "unused by" not in caplog.text
