"""``max_memory`` in the bench: evaluation runs in micro-batches, scores and keys unchanged."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch
from batch_rounding import assert_confusions_match
from bench_helpers import tiny_config
from rich.console import Console

from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.bench.config import from_mapping
from robustseg.bench.families import CLEAN, PlannedCell
from robustseg.bench.grid import prepare
from robustseg.bench.identity import config_hash
from robustseg.bench.train_and_evaluate import eval_cell, load_trained
from robustseg.errors import ConfigError
from robustseg.rundir.store import BenchStore

CLEAN_CELL = PlannedCell(CLEAN, None, 0.0)


def small_config(out: Path, **changes: object) -> BenchConfig:
    return tiny_config(
        out,
        **{
            "max_train_items": 4,
            "max_test_items": 4,
            "defenses": (ComponentSpec("none"),),
            "attacks": (ComponentSpec("fgsm"),),
            "eps": (0.0, 0.05),
            "dataset_args": {"num_items": 4},
            "eval_batch_size": 4,
            **changes,
        },
    )  # type: ignore[arg-type]


def test_max_memory_is_checked_and_kept_as_given() -> None:
    assert from_mapping({"max_memory": "4GiB"}).max_memory == "4GiB"
    assert from_mapping({"max_memory": 1024}).max_memory == 1024
    with pytest.raises(ConfigError, match="max_memory"):
        from_mapping({"max_memory": "lots"})
    with pytest.raises(ConfigError, match="max_memory"):
        from_mapping({"max_memory": 0})


def test_max_memory_is_no_part_of_the_config_hash(tmp_path: Path) -> None:
    config = small_config(tmp_path)
    assert config_hash(replace(config, max_memory="1KiB")) == config_hash(config)


@pytest.mark.slow
def test_max_memory_gives_the_same_results_and_reuses_the_directory(tmp_path: Path) -> None:
    plain = small_config(tmp_path / "a")
    first = run_bench(plain, progress=False)
    # A fresh directory with a budget of one image per micro-batch: the same scores.
    budget = run_bench(small_config(tmp_path / "b", max_memory=1), progress=False)
    assert [c.miou for c in budget.cells] == [c.miou for c in first.cells]
    # The finished directory with a budget is the same config (no "different config").
    again = run_bench(replace(plain, max_memory="1KiB"), progress=False)
    assert [c.miou for c in again.cells] == [c.miou for c in first.cells]
    assert again.config_hash == first.config_hash


def test_eval_cell_runs_micro_batches_under_the_budget(tmp_path: Path) -> None:
    config = small_config(tmp_path / "out")
    run_bench(config, progress=False)
    store = BenchStore(config.out)
    matrices = {}
    for max_memory in (None, 1):
        prep = prepare(replace(config, max_memory=max_memory))
        train_hash = prep.keys.train_hash(config.models[0], config.defenses[0])
        record = store.training_record(train_hash)
        assert record is not None
        model = load_trained(prep, store, record)
        batches: list[int] = []
        model.register_forward_pre_hook(
            lambda _m, args, seen=batches: seen.append(int(args[0].shape[0]))
        )
        _, matrices[max_memory] = eval_cell(
            prep, store, record, model, CLEAN_CELL, progress=False, console=Console(quiet=True)
        )
        # Under the budget every forward is one image (the cost of one is measured first).
        assert set(batches) == ({4} if max_memory is None else {1})
    assert_confusions_match(torch.from_numpy(matrices[1]), torch.from_numpy(matrices[None]))
