"""The strong evaluation (``strong``, ``--strong``): sea joins every training's attacks, its
cells carry SEA's dataset-level worst case, and the default run is unchanged."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from bench_helpers import tiny_config

from robustseg.attacks.sea import SEA, per_image_worst
from robustseg.attacks.traits import strong_entries
from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.bench.grid import prepare
from robustseg.bench.strong import strong_attacks, with_strong
from robustseg.bench.train_and_evaluate import bench_attack, load_trained
from robustseg.cli import main
from robustseg.errors import ConfigError
from robustseg.metrics import per_image_confusion
from robustseg.rundir.records import WORST_CASE
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore

SEA_STEPS = 3  # one iteration per stage of the radius schedule


def strong_config(out: Path) -> BenchConfig:
    return tiny_config(
        out,
        attacks=(ComponentSpec("pgd", {"steps": 2}),),
        eps=(0.0, 0.03),
        strong=True,
        strong_steps=SEA_STEPS,
        diagnostics=False,
    )


def test_strong_appends_sea_once(tmp_path: Path) -> None:
    config = strong_config(tmp_path)
    added = strong_attacks(config, 2)
    assert added == (ComponentSpec("sea", {"steps": SEA_STEPS}),)
    grid = with_strong(config, 2)
    assert [a.display for a in grid.attacks] == ["pgd", "sea"]
    assert with_strong(grid, 2) == grid  # idempotent: sea is listed now
    listed = tiny_config(tmp_path, attacks=(ComponentSpec("sea", {"steps": 6}),), strong=True)
    assert with_strong(listed, 2) is listed  # a listed sea is kept as the user set it
    plain = tiny_config(tmp_path)
    assert with_strong(plain, 11) is plain  # strong off: nothing added
    assert strong_attacks(BenchConfig(strong=True), 2) == (ComponentSpec("sea"),)


def test_advlib_entries_need_three_classes() -> None:
    assert strong_entries(2) == ["sea"]
    if importlib.util.find_spec("adv_lib") is None:
        assert strong_entries(11) == ["sea"]
    else:  # untargeted L-inf entries (asma is targeted, pdgd L2 only)
        advlib = ["advlib:alma_prox", "advlib:dag", "advlib:pdpgd"]
        assert strong_entries(11) == ["sea", *advlib]


def test_default_run_adds_nothing(tmp_path: Path) -> None:
    config = tiny_config(tmp_path / "o")
    prep = prepare(config)
    assert prep.config == config
    assert config.to_dict()["strong"] is False and config.to_dict()["diagnostics"] is None


def test_strong_keys_are_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert BenchConfig(strong="on").strong is True  # type: ignore[arg-type]
    for flags, message in (
        (["--strong-steps", "0"], "Expected argument `strong_steps` to be an int >= 1, but got 0"),
        (["--max-memory", "lots"], "max_memory"),
    ):
        with pytest.raises(SystemExit) as info:
            main(["bench", "--out", str(tmp_path / "o"), "--no-progress", "--strong", *flags])
        assert info.value.code == 1
        assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_strong_steps_without_strong_or_below_sea_minimum_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--strong-steps without --strong was ignored without a word; a budget SEA refuses was
    accepted up front and then named SEA's `schedule` and `steps`."""
    with pytest.raises(ConfigError, match="`strong` is off"):
        strong_attacks(BenchConfig(strong_steps=5), 2)
    with pytest.raises(ConfigError, match=r"`strong_steps`.*'sea' refuses 2"):
        strong_attacks(BenchConfig(strong=True, strong_steps=2), 2)
    assert strong_attacks(BenchConfig(strong=True, strong_steps=3), 2)[0].args == {"steps": 3}
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as info:
        main(["bench", "--out", str(out), "--no-progress", "--quick", "--strong-steps", "5"])
    assert info.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("Error: `strong_steps` = 5") and "--strong" in err, err
    assert not (out / "results.json").exists()


@pytest.fixture(scope="module")
def strong_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[BenchConfig, BenchResults, int]:
    calls = [0]
    perturb = SEA._perturb

    def counted(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        calls[0] += 1
        return perturb(self, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(SEA, "_perturb", counted)
        config = strong_config(tmp_path_factory.mktemp("strong") / "out")
        results = run_bench(config, progress=False)
    return config, results, calls[0]


@pytest.mark.slow
def test_strong_run_covers_sea_in_the_worst_case(
    strong_run: tuple[BenchConfig, BenchResults, int],
) -> None:
    config, results, _ = strong_run
    assert [a["label"] for a in results.config["attacks"]] == ["pgd", "sea"]
    assert results.config["strong"] is True and results.attacks == ["pgd", "sea", WORST_CASE]
    doc = json.loads((config.out / "results.json").read_text())
    assert [a["name"] for a in doc["config"]["attacks"]] == ["pgd", "sea"]
    for defense in ("none", "at"):
        worst = results.cell("segformer", defense, WORST_CASE, 0.03)
        assert worst is not None and worst.worst_of == ["pgd", "sea"]
        for attack in ("pgd", "sea"):
            assert worst.miou <= results.cell("segformer", defense, attack, 0.03).miou + 1e-9


@pytest.mark.slow
def test_sea_cell_holds_both_worst_cases_from_one_attack(
    strong_run: tuple[BenchConfig, BenchResults, int],
) -> None:
    config, results, calls = strong_run
    assert calls == 2  # one batch per sea cell, two trainings: sea ran once per cell
    prep = prepare(config)
    store = BenchStore(config.out)
    sea_spec = prep.config.attacks[1]
    for model_spec, defense_spec in prep.trainings():
        record = store.training_record(prep.keys.train_hash(model_spec, defense_spec))
        cached = store.cell(prep.keys.cell_hash(record["train_hash"], sea_spec, 0.03))
        assert cached is not None
        info, matrices = cached
        level = info["dataset_level"]
        assert level["runs"] == ["balanced-masked-ce", "masked-ce", "js"]
        assert sum(level["chosen"].values()) == matrices.shape[0]
        cell = results.cell("segformer", defense_spec.display, "sea", 0.03)
        assert cell.dataset_level_miou == pytest.approx(level["miou"])
        assert level["miou"] <= cell.miou + 1e-9  # never above the per-image worst case
        # The cached matrices are the per-image worst of the runs, as sea itself returns.
        model = load_trained(prep, store, record)
        test = prep.test_set
        images, labels = test.images, test.masks  # one size: stacked
        model.eval()
        runs = bench_attack(prep, sea_spec, 0.03).runs(
            model, images, labels, sample_ids=list(range(len(test)))
        )
        with torch.no_grad():
            per_run = torch.stack(
                [
                    per_image_confusion(model(adv), labels, test.num_classes, test.ignore_index)
                    for adv in runs.values()
                ]
            )
        pick = per_image_worst(per_run)
        expected = per_run[pick, torch.arange(per_run.shape[1])].numpy()
        assert np.array_equal(matrices, expected)


@pytest.mark.slow
def test_strong_rerun_is_cached(strong_run: tuple[BenchConfig, BenchResults, int]) -> None:
    config, results, _ = strong_run
    cells = {p: p.stat().st_mtime_ns for p in (config.out / "cache" / "cells").glob("*")}
    again = run_bench(config, progress=False)
    assert {p: p.stat().st_mtime_ns for p in (config.out / "cache" / "cells").glob("*")} == cells
    assert [c.miou for c in again.cells] == [c.miou for c in results.cells]


def test_sanity_counts_the_iterations_of_sea_and_apgd() -> None:
    from robustseg.bench.sanity import iterations

    assert iterations({"name": "sea", "args": {}}) == 900  # 300 per loss, 3 losses
    assert iterations({"name": "sea", "args": {"steps": 3, "losses": ["js"]}}) == 3
    assert iterations({"name": "apgd", "args": {}}) == 100
    assert iterations({"name": "pgd", "args": {}}) == 10 and iterations({"name": "fgsm"}) == 1
    assert iterations({"name": "ta:FGSM"}) == 1 and iterations({"name": "ta:PGD"}) == 10
    assert iterations({"name": "random-search"}) is None  # gradient-free: not compared
    assert iterations({"name": "not-registered-any-more"}) is None
