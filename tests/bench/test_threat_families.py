"""The bench speaks every threat: L-p, universal, patch and corruption cells, end to end.

One tiny real bench (SegFormer tiny, 32 px synthetic-indoor, 1 epoch) with PGD and FGSM,
``universal``, ``patch`` with both goals at two areas and two corruptions at two
severities: its results.json, its cache (fitted states, patch PNGs), a rerun that reuses
everything, a resume that loads the fitted state instead of fitting again, the report and
``robustseg show``; then the config errors and a schema-2 file.
"""

from __future__ import annotations

import io
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from bench_helpers import tiny_config
from cli_exit import cli_exit_code as exit_code
from PIL import Image
from rich.console import Console

from robustseg.attacks._printable import PRINTABLE_RANGE
from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.bench.config import from_mapping
from robustseg.bench.families import PlannedCell, attack_family
from robustseg.bench.grid import prepare
from robustseg.errors import ConfigError, UnknownNameError
from robustseg.report import publish_report
from robustseg.rundir.records import CORRUPTION_WORST, MEAN_CORRUPTION, PATCH_WORST, WORST_CASE
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore

PATCH_ARGS = {"steps": 2, "printable": True}
ATTACKS = (
    ComponentSpec("pgd", {"steps": 2}),
    ComponentSpec("fgsm"),
    ComponentSpec("universal", {"steps": 2}),
    ComponentSpec("patch", {**PATCH_ARGS, "target": "obstacle-to-free"}, "patch-o2f"),
    ComponentSpec("patch", {**PATCH_ARGS, "target": "free-to-obstacle"}, "patch-f2o"),
)
CORRUPTIONS = ("gaussian_noise", "robot:low-light")


def family_config(out: Path, **changes: Any) -> BenchConfig:
    base = tiny_config(
        out,
        defenses=(ComponentSpec("none"),),
        attacks=ATTACKS,
        patch_areas=(0.05, 0.1),
        corruptions=CORRUPTIONS,
        severities=(1, 3),
    )
    return replace(base, **changes)


def _mtimes(store: BenchStore) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in store.cells.iterdir()}


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("families")
    config = family_config(out)
    results = run_bench(config, progress=False)
    publish_report(results, out)
    store = BenchStore(out)
    return {"config": config, "results": results, "store": store, "mtimes": _mtimes(store)}


def _cells(results: BenchResults, family: str, attack: str) -> dict[float, Any]:
    return {c.column: c for c in results.cells if (c.family, c.attack) == (family, attack)}


@pytest.mark.slow  # the module's bench: about 25 s on one CPU thread
def test_results_json_has_every_family_with_its_columns(bench: dict[str, Any]) -> None:
    doc = json.loads((bench["store"].root / "results.json").read_text())
    assert doc["schema"] == "robustseg.bench/3" and doc["complete"] and doc["missing"] == []
    assert doc["threats"] == {
        "lp": ["pgd", "fgsm"],
        "universal": ["universal"],
        "patch": ["patch-o2f", "patch-f2o"],
        "corruption": list(CORRUPTIONS),
    }
    columns: dict[tuple[str, str], set[float]] = {}
    for cell in doc["cells"]:
        columns.setdefault((cell["family"], cell["attack"]), set()).add(cell["column"])
    assert columns[("lp", "pgd")] == columns[("universal", "universal")] == {0.0, 0.02, 0.1}
    assert columns[("patch", "patch-o2f")] == columns[("patch", PATCH_WORST)] == {0.05, 0.1}
    assert columns[("corruption", "gaussian_noise")] == {1.0, 3.0}
    assert columns[("corruption", CORRUPTION_WORST)] == {1.0, 3.0}
    assert columns[("corruption", MEAN_CORRUPTION)] == {0.0, 1.0, 3.0}  # 0: every severity
    by_family = {c["family"]: c for c in doc["cells"] if c["kind"] == "attack"}
    assert by_family["patch"]["eps"] == 1.0 and by_family["corruption"]["eps"] == 0.0
    assert by_family["universal"]["eps"] == by_family["universal"]["column"]
    loaded = BenchResults.load(bench["store"].root)
    assert loaded.families == ["lp", "universal", "patch", "corruption"]
    assert loaded.attacks == ["pgd", "fgsm", WORST_CASE]  # the L-p matrix as before


@pytest.mark.slow  # the module's bench: about 25 s on one CPU thread
def test_summary_rows_are_the_worst_and_the_mean_of_their_family(bench: dict[str, Any]) -> None:
    results: BenchResults = bench["results"]
    lp_worst = _cells(results, "lp", WORST_CASE)
    assert lp_worst[0.02].worst_of == ["pgd", "fgsm"]  # universal is not an L-p attack
    for family, worst, rows in (
        ("patch", PATCH_WORST, ["patch-o2f", "patch-f2o"]),
        ("corruption", CORRUPTION_WORST, list(CORRUPTIONS)),
    ):
        for column, cell in _cells(results, family, worst).items():
            # Per image the worst: never above any row's mean per-image mIoU.
            members = [_cells(results, family, r)[column] for r in rows]
            assert cell.mean_image_miou <= min(m.mean_image_miou for m in members) + 1e-12
            assert cell.worst_of == rows
    means = _cells(results, "corruption", MEAN_CORRUPTION)
    for severity in (1.0, 3.0):
        expected = np.mean([_cells(results, "corruption", n)[severity].miou for n in CORRUPTIONS])
        assert means[severity].miou == pytest.approx(expected)
    assert means[0.0].miou == pytest.approx((means[1.0].miou + means[3.0].miou) / 2)


@pytest.mark.slow  # the module's bench: about 25 s on one CPU thread
def test_fitted_states_and_patch_images_are_cached_beside_their_cells(
    bench: dict[str, Any],
) -> None:
    prep, store = prepare(bench["config"]), bench["store"]
    train_hash = prep.keys.train_hash(*prep.trainings()[0])
    fitted = [c for c in prep.cell_plan() if c.family in ("universal", "patch")]
    assert len(fitted) == 6  # universal at 2 eps, 2 patch goals at 2 areas
    low, high = (round(v * 255) for v in PRINTABLE_RANGE)
    for cell in fitted:
        cell_hash = prep.cell_hash(train_hash, cell)
        path = store.fitted_path(cell_hash)
        assert path.is_file() and path.with_suffix(".json").is_file()
        sidecar = json.loads(path.with_suffix(".json").read_text())
        assert sidecar["fit"]["steps"] == 2 and sidecar["fit"]["images"] > 0
        record = json.loads((store.cells / f"{cell_hash}.json").read_text())
        assert record["family"] == cell.family and record["fitted"] is True
        if cell.family != "patch":
            assert not store.patch_png(cell_hash).exists()
            assert np.asarray(Image.open(store.universal_png(cell_hash))).shape == (32, 32, 3)
            continue
        assert sidecar["attack"]["area"] == cell.column
        patch = np.asarray(Image.open(store.patch_png(cell_hash)))
        assert patch.ndim == 3 and patch.shape[2] == 3
        assert low <= patch.min() and patch.max() <= high  # printable as saved
        scenes = np.asarray(Image.open(store.scenes_png(cell_hash)))
        assert scenes.shape[0] == 32 and scenes.shape[1] == 4 * 32  # four test scenes


@pytest.mark.slow  # the module's bench: about 25 s on one CPU thread
def test_a_rerun_is_fully_cached_and_a_resume_loads_the_fitted_state(
    bench: dict[str, Any],
) -> None:
    config, store = bench["config"], bench["store"]
    buffer = io.StringIO()
    run_bench(config, progress=False, console=Console(file=buffer, width=200))
    assert "all 1 trainings and 15 cells reused from the cache" in buffer.getvalue()
    assert _mtimes(store) == bench["mtimes"]  # nothing fitted, evaluated or written again
    # A run interrupted after the fit: the cell is gone, its fitted state is there.
    prep = prepare(config)
    train_hash = prep.keys.train_hash(*prep.trainings()[0])
    cell = next(c for c in prep.cell_plan() if c.family == "patch")
    cell_hash = prep.cell_hash(train_hash, cell)
    fitted_time = store.fitted_path(cell_hash).stat().st_mtime_ns
    before = store.cell(cell_hash)
    (store.cells / f"{cell_hash}.json").unlink()
    run_bench(config, progress=False)
    again = store.cell(cell_hash)
    assert again is not None and before is not None and again[0]["fitted"] is False
    assert store.fitted_path(cell_hash).stat().st_mtime_ns == fitted_time
    np.testing.assert_array_equal(again[1], before[1])  # the loaded patch scores the same


@pytest.mark.slow  # the module's bench: about 25 s on one CPU thread
def test_the_report_and_show_have_a_panel_per_family(
    bench: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    root = bench["store"].root
    html = (root / "report.html").read_text()
    for family in ("universal", "patch", "corruption"):
        assert f'id="threat-{family}"' in html
    assert 'class="patch-image"' in html and 'class="scenes"' in html
    assert html.count('alt="the patch ') == 2  # both goals, at the largest area
    assert html.count('alt="the perturbation universal, eps 0.1, segformer / none') == 1
    assert "mIoU per corruption (the mean over the severities)" in html
    markdown = (root / "matrix.md").read_text()
    assert "## Adversarial patches" in markdown and "| none | " in markdown
    assert "mean-corruption: mean corruption mIoU" in markdown
    assert exit_code(["show", str(root)]) == 0
    shown = capsys.readouterr().out
    for text in ("Universal perturbations", "Adversarial patches", "Natural corruptions"):
        assert text in shown
    assert "area 0.05" in shown and "severity 3" in shown and "robot:low-light" in shown
    exit_code(["show", str(root), str(root)])  # compared with itself: every difference is 0
    compared = capsys.readouterr().out
    assert "worst-case:patch: mIoU" in compared and "mean-corruption" in compared
    assert "(+0.000)" in compared and "(-" not in compared


def test_bench_flags_reach_the_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for flag, value, key in (
        ("--patch-areas", "0.05,1.5", "patch_areas"),
        ("--severities", "1,6", "severities"),
        ("--corruptions", "fog,gausian_noise", "corruptions"),
    ):
        assert exit_code(["bench", "--out", str(tmp_path / "x"), flag, value]) != 0
        captured = capsys.readouterr()
        assert f"`{key}`" in captured.out + captured.err
    assert not (tmp_path / "x").exists()  # refused before any work


def test_family_cell_keys_hold_family_column_and_attack_and_keep_the_lp_keys(
    tmp_path: Path,
) -> None:
    plain = prepare(tiny_config(tmp_path))
    mixed = prepare(family_config(tmp_path, defenses=plain.config.defenses))
    for model, defense in plain.trainings():
        train = plain.keys.train_hash(model, defense)
        assert mixed.keys.train_hash(model, defense) == train
        lp = [c for c in plain.cell_plan()]
        assert [plain.cell_hash(train, c) for c in lp] == [mixed.cell_hash(train, c) for c in lp]
    train = mixed.keys.train_hash(*mixed.trainings()[0])
    keys = {(c.family, c.label, c.column): mixed.cell_hash(train, c) for c in mixed.cell_plan()}
    assert len(set(keys.values())) == len(keys)
    more_steps = replace(
        mixed.config, attacks=(*ATTACKS[:3], replace(ATTACKS[3], args={**PATCH_ARGS, "steps": 3}))
    )
    changed = prepare(more_steps)
    cell = PlannedCell("patch", more_steps.attacks[3], 0.05)
    assert changed.cell_hash(train, cell) != keys[("patch", "patch-o2f", 0.05)]
    fog = PlannedCell("corruption", ComponentSpec("gaussian_noise"), 1.0)
    assert changed.cell_hash(train, fog) == keys[("corruption", "gaussian_noise", 1.0)]


def test_attack_families_come_from_the_registry() -> None:
    assert [attack_family(n) for n in ("pgd", "sea", "universal", "patch")] == [
        "lp",
        "lp",
        "universal",
        "patch",
    ]


def test_config_errors_name_the_key_and_the_value(tmp_path: Path) -> None:
    for areas in ([1.5], [0.0], "0.05,abc"):
        with pytest.raises(ConfigError, match="patch_areas"):
            from_mapping({"patch_areas": areas})
    typo = tiny_config(tmp_path, corruptions=("fog", "gausian_noise"))  # checked by prepare
    with pytest.raises(UnknownNameError, match=r"`corruptions`: .*Did you mean 'gaussian_noise'"):
        prepare(typo)
    with pytest.raises(ConfigError, match=r"`severities`.*1\.\.5, but got 6"):
        from_mapping({"severities": [1, 6]})
    with pytest.raises(ConfigError, match="severities"):
        from_mapping({"severities": []})
    patch = ComponentSpec("patch", {"area": 0.05})
    with pytest.raises(ConfigError, match=r"no `area` in the args of the patch") as error:
        prepare(tiny_config(tmp_path, attacks=(patch,), patch_areas=(0.05,)))
    assert "patch_areas = [0.05]" in str(error.value.hint)
    with pytest.raises(ConfigError, match="Expected `patch_areas` to list at least one area"):
        prepare(tiny_config(tmp_path, attacks=(ComponentSpec("patch", {"steps": 1}),)))


def test_corruption_groups_expand_to_their_names() -> None:
    from robustseg.corruptions.common import COMMON

    config = from_mapping({"corruptions": "robot,fog,common", "severities": "3,1"})
    assert config.severities == (1, 3)
    robot = [n for n in config.corruptions if n.startswith("robot:")]
    assert robot and config.corruptions[: len(robot)] == tuple(robot)
    assert set(config.corruptions) == set(robot) | set(COMMON) and len(config.corruptions) == 21
    assert from_mapping({"patch_areas": "0.1, 0.02"}).patch_areas == (0.02, 0.1)


def test_a_fit_sees_the_same_batches_whatever_epoch_training_left(tmp_path: Path) -> None:
    from robustseg.bench.families import create_threat
    from robustseg.bench.fitted_cells import fit_or_load
    from robustseg.engine import build_model

    config = tiny_config(
        tmp_path,
        attacks=(ComponentSpec("universal", {"steps": 3}),),
        dataset_args={"num_items": 8, "augment": True},
        max_train_items=4,
        eval_batch_size=2,
    )
    prep = prepare(config)
    model = build_model("segformer", num_classes=prep.train_set.num_classes, variant="tiny")
    cell = next(c for c in prep.cell_plan() if c.family == "universal")
    digests = []
    for epoch in (0, 3):  # training leaves the split at its last epoch's augmentation
        prep.train_set.set_epoch(epoch)
        attack = create_threat(cell, config.seed)
        assert fit_or_load(prep, BenchStore(tmp_path / str(epoch)), model, attack, "c", save=True)
        digests.append(attack.fit_digest())
    assert digests[0] == digests[1]
    loaded = create_threat(cell, config.seed)
    assert not fit_or_load(prep, BenchStore(tmp_path / "0"), model, loaded, "c", save=False)
    assert loaded.fit_digest() == digests[0]
