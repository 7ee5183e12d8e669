"""The bench's ``certified`` family (config key ``certify``), end to end.

One tiny real bench (SegFormer tiny, 32 px synthetic-indoor, 4 test images, ``none`` and
``gaussian``, n0 4, n 32, two sigmas, three radii): its certified records equal
``robustseg.certify`` run on the same images with the same ids and seed, reruns compute
nothing, a changed sigma recomputes only its cells and new radii none, a lost cell is
certified again identically, shards of workers compute the same cells, and matrix.md,
``robustseg show`` and report.html carry the numbers; then the config errors.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from bench_helpers import tiny_config
from cli_exit import cli_exit_code as exit_code

from robustseg._atomic import json_ready
from robustseg._provenance import stable_hash
from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.bench.cache_format import CACHE_FORMAT
from robustseg.bench.config import from_mapping
from robustseg.bench.grid import prepare
from robustseg.bench.identity import config_hash, versions_key
from robustseg.bench.workers import run_worker
from robustseg.certify import certified_scores, certify
from robustseg.engine import load_model
from robustseg.errors import ConfigError
from robustseg.report import publish_report
from robustseg.rundir.labels import format_value
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore

CERTIFY = {"sigma": [0.12, 0.25], "n0": 4, "n": 32, "alpha": 0.01, "radii": [0.0, 0.02, 0.05]}


def certified_config(out: Path, **changes: Any) -> BenchConfig:
    base = tiny_config(
        out,
        defenses=(ComponentSpec("none"), ComponentSpec("gaussian", {"sigma": 0.25})),
        attacks=(ComponentSpec("fgsm"),),
        eps=(0.0, 0.02),
        max_test_items=4,
        eval_batch_size=3,  # 4 images: two batches of certification
        certify=CERTIFY,
    )
    return replace(base, **changes)


def _npy(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in (out / "cache" / "cells").glob("*.npy")}


def _mtimes(out: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in (out / "cache" / "cells").iterdir()}


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("certified")
    config = certified_config(out)
    results = run_bench(config, progress=False)
    publish_report(results, out)
    return {"config": config, "results": results, "out": out, "mtimes": _mtimes(out)}


def _certified_hashes(config: BenchConfig) -> dict[float, list[str]]:
    prep = prepare(config)
    hashes: dict[float, list[str]] = {}
    for model, defense in prep.trainings():
        train = prep.keys.train_hash(model, defense)
        for cell in prep.cell_plan():
            if cell.family == "certified":
                hashes.setdefault(cell.column, []).append(prep.cell_hash(train, cell))
    return hashes


@pytest.mark.slow  # the module's benches: about two minutes on one CPU thread
def test_certified_records_equal_certify_on_the_same_images(bench: dict[str, Any]) -> None:
    results, config, out = bench["results"], bench["config"], bench["out"]
    assert results.complete and not results.missing
    assert len(results.certified) == 2 * 2 * 3  # defenses x sigmas x radii
    prep = prepare(config)
    test = prep.test_set
    images, labels = torch.stack(list(test.images)), torch.stack(list(test.masks))
    for training in results.trainings:
        model, _ = load_model(out / training.checkpoint)
        for sigma in CERTIFY["sigma"]:
            got = certify(
                model.eval(), images, sigma=sigma, n0=4, n=32, alpha=0.01,
                radius=CERTIFY["radii"], sample_ids=list(range(len(test))), seed=config.seed,
                batch_size=config.eval_batch_size,  # per pass: the bench's float rounding
            )  # fmt: skip
            smoothed = got.smoothed_confusion(labels).sum(dim=0)
            for radius, counts in zip(CERTIFY["radii"], got.confusion(labels), strict=True):
                expected = certified_scores(
                    counts.sum(dim=0), radius=radius, smoothed=smoothed,
                    class_names=test.class_names, free_class=test.free_class,
                )  # fmt: skip
                cell = results.certified_cell(training.model, training.defense, sigma, radius)
                assert cell is not None
                assert cell.certified_miou == expected.certified_miou
                assert cell.abstain_rate == expected.abstain_rate
                assert cell.certified_obstacle_as_free == expected.certified_obstacle_as_free
                assert cell.certified_free_recall == expected.certified_free_recall
                assert cell.smoothed_miou == pytest.approx(expected.smoothed_miou)
                assert cell.num_pixels == expected.num_pixels == 4 * 32 * 32
    abstains = [c.abstain_rate for c in results.certified]
    assert min(abstains) > 0 and max(abstains) <= 1  # certificates of both kinds


@pytest.mark.slow
def test_results_json_holds_the_certified_records_and_reads_back(bench: dict[str, Any]) -> None:
    out = bench["out"]
    document = json.loads((out / "results.json").read_text())
    assert document["schema"] == "robustseg.bench/3"
    keys = {c["model"] + "/" + c["defense"] + f"/{c['sigma']:g}/{c['radius']:g}" for c in
            document["certified"]}  # fmt: skip
    assert len(keys) == 12
    again = BenchResults.load(out)
    read = json_ready([c.to_dict() for c in again.certified])  # NaN as null on both sides
    assert read == json_ready([c.to_dict() for c in bench["results"].certified])
    del document["certified"]  # a file written before the key existed
    assert BenchResults.from_dict(document).certified == []


@pytest.mark.slow
def test_a_rerun_computes_nothing_and_a_changed_sigma_only_its_cells(
    bench: dict[str, Any],
) -> None:
    out, config = bench["out"], bench["config"]
    again = run_bench(config, progress=False)
    assert _mtimes(out) == bench["mtimes"]  # nothing certified (or written) again
    assert [c.key for c in again.certified] == [c.key for c in bench["results"].certified]
    before = _npy(out)
    more_radii = replace(config, certify={**CERTIFY, "radii": [0.0, 0.02, 0.05, 0.08]})
    widened = run_bench(more_radii, progress=False, overwrite=True)
    assert _npy(out) == before  # a new radius needs no new samples
    assert len(widened.certified) == 2 * 2 * 4 and widened.complete
    other_sigma = replace(config, certify={**CERTIFY, "sigma": [0.12, 0.5]})
    run_bench(other_sigma, progress=False, overwrite=True)
    added = set(_npy(out)) - set(before)
    assert added == {f"{h}.npy" for h in _certified_hashes(other_sigma)[0.5]}
    assert {f"{h}.npy" for h in _certified_hashes(config)[0.12]} <= set(before)


@pytest.mark.slow
def test_a_lost_cell_is_certified_again_identically(bench: dict[str, Any]) -> None:
    out, config = bench["out"], bench["config"]
    store = BenchStore(out)
    lost = _certified_hashes(config)[0.25][1]
    saved = store.cell_npy(lost).read_bytes()
    store.cell_json(lost).unlink()  # as if killed before its record was written
    results = run_bench(config, progress=False, overwrite=True)
    assert store.cell_npy(lost).read_bytes() == saved
    assert json.loads(store.cell_json(lost).read_text())["family"] == "certified"
    assert results.complete


@pytest.mark.slow
def test_shards_of_workers_compute_the_same_certified_cells(
    bench: dict[str, Any], tmp_path: Path
) -> None:
    out = tmp_path / "sharded"
    config = certified_config(out)
    first = run_worker(config, shard=(0, 2), worker="s0")
    second = run_worker(config, shard=(1, 2), worker="s1")
    assert len(first.cells) == len(second.cells) == 1 + 1 + 2  # clean, fgsm, two sigmas
    reference = _npy(bench["out"])
    for name, data in _npy(out).items():
        assert reference[name] == data, name
    merged = run_bench(config, progress=False, merge=True)
    assert merged.complete and len(merged.certified) == 12


@pytest.mark.slow
def test_matrix_md_show_and_the_report_carry_the_certified_numbers(
    bench: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    out, results = bench["out"], bench["results"]
    cell = results.certified_cell("segformer", "gaussian", 0.25, 0.02)
    assert cell is not None
    text = (out / "matrix.md").read_text()
    section = text[text.index("## Certified robustness") :]
    assert (
        "sigma=0.25" in section
        and "| defense | clean | smoothed | R=0 | R=0.02 | R=0.05 |" in section
    )
    assert format_value(cell.certified_miou) in section
    assert format_value(cell.abstain_rate) in section
    assert exit_code(["show", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "certified mIoU" in shown and "abstain rate" in shown and "R=0.05" in shown
    assert format_value(cell.certified_obstacle_as_free) in shown
    html = (out / "report.html").read_text()
    assert 'id="threat-certified"' in html and "certified obstacle-as-free" in html
    assert format_value(cell.certified_miou) in html
    assert exit_code(["show", str(out), str(out)]) == 0  # compared side by side
    assert "sigma=0.25" in capsys.readouterr().out


def test_a_config_without_certify_plans_and_hashes_as_before(tmp_path: Path) -> None:
    config = tiny_config(tmp_path)
    assert config.certify is None
    typed = {k: v for k, v in config.to_dict().items() if k not in ("out", "max_memory")}
    assert typed.pop("export") is None  # an unhashed key (robustseg.bench.identity)
    assert typed.pop("certify") is None  # hashed as before the key existed:
    before = {"config": typed, "versions": versions_key(), "cache_format": CACHE_FORMAT}
    assert config_hash(config) == stable_hash(before)
    with_certify = replace(config, certify={"sigma": 0.25})
    assert config_hash(with_certify) != config_hash(config)
    plan = [c.family for c in prepare(replace(config, certify={"sigma": [0.25, 0.5]})).cell_plan()]
    assert plan.count("certified") == 2 and plan[-2:] == ["certified", "certified"]
    assert "certified" not in [c.family for c in prepare(config).cell_plan()]


def test_certify_values_are_normalised() -> None:
    config = from_mapping({"certify": {"sigma": 0.5, "radii": [0.5, 0, 0.25, 0.5]}})
    assert config.certify == {
        "sigma": [0.5], "n0": 100, "n": 1000, "alpha": 0.001,
        "radii": [0.0, 0.25, 0.5], "correction": "holm",
    }  # fmt: skip


@pytest.mark.parametrize(
    ("table", "named"),
    [
        ({"sigma": 0}, "certify.sigma"),
        ({"sigma": [0.25, -1]}, "certify.sigma"),
        ({"sigma": "big"}, "certify.sigma"),
        ({"n0": 0}, "certify.n0"),
        ({"n": 0.5}, "certify.n"),
        ({"alpha": 1}, "certify.alpha"),
        ({"alpha": 0}, "certify.alpha"),
        ({"radii": [0.1, -0.1]}, "certify.radii"),
        ({"radii": []}, "certify.radii"),
        ({"correction": "holmes"}, "certify.correction"),
        ({"sigmas": 0.25}, "certify.sigma"),  # the closest key is suggested
        ({"batch_size": 8}, "eval_batch_size"),
        ({"max_memory": "1GiB"}, "max_memory"),
    ],
)
def test_bad_certify_values_are_one_error_naming_the_key(table: dict, named: str) -> None:
    with pytest.raises(ConfigError) as raised:
        from_mapping({"certify": table})
    assert named in raised.value.message
    assert ";" not in raised.value.message  # one error


def test_certify_must_be_a_table_in_a_toml_file(tmp_path: Path) -> None:
    file = tmp_path / "bench.toml"
    file.write_text("certify = 0.25\n")
    from robustseg.bench.config_file import load_config

    with pytest.raises(ConfigError, match="`certify` to be a table"):
        load_config(file)
    file.write_text("certify = { sigma = [0.12, 0.25], n0 = 10, n = 100, radii = [0, 0.1] }\n")
    assert load_config(file).certify["sigma"] == [0.12, 0.25]
    assert np.isclose(load_config(file).certify["alpha"], 0.001)
