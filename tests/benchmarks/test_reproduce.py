"""benchmarks/reproduce.py: every real spec parses its published table (dry run), its
document names the spec's commit, processor and tolerance right below the table, and a
real tiny bench is rerun end to end and compared cell by cell."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = Path(__file__).resolve().parent / "reproduce_fixture"


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("reproduce", ROOT / "benchmarks" / "reproduce.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["reproduce"] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


reproduce = _script()
NAMES = reproduce.known_names()


def test_the_issue_tables_have_specs() -> None:
    assert {"camvid-finetune", "camvid-scratch", "default", "threats-synthetic"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_dry_run_parses_the_published_table(name: str, capsys: pytest.CaptureFixture) -> None:
    spec = reproduce.load_spec(name)
    cells = reproduce.published_cells(spec)
    assert reproduce.main([name, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert f"dry run: {len(cells)} published cells, nothing run" in out
    for command in spec.commands:
        assert f"  $ {command}" in out
    # every row and column maps to a cell locator
    for cell in cells:
        family, _, column = cell.key.partition("@")
        assert cell.key == "clean" or (family and column), cell
        if spec.reader == "bench" and family == "certified":
            sigma, radius, field = column.split("@")
            assert float(sigma) > 0 and float(radius) >= 0 and field, cell
        elif spec.reader == "bench":
            assert cell.model and cell.attack and (cell.key == "clean" or float(column) > 0)


@pytest.mark.parametrize("name", NAMES)
def test_document_names_the_specs_facts_below_the_table(name: str) -> None:
    spec = reproduce.load_spec(name)
    lines = (ROOT / spec.document).read_text(encoding="utf-8").splitlines()
    table = reproduce.find_table(reproduce.parse_tables("\n".join(lines)), spec.table[-1], name)
    below = next(line.strip() for line in lines[table.end :] if line.strip())
    assert below == reproduce.doc_line(spec), f"{spec.document}: the line below the table"
    placeholder = "(placeholder, not yet measured over seeds)"
    assert (placeholder in below) == (placeholder in spec.tolerance_note)


def test_threat_locators_read_the_published_numbers(tmp_path: Path) -> None:
    """The committed measurements the threat table was rendered from give back its numbers."""
    spec = reproduce.load_spec("threats-synthetic")
    cells = reproduce.published_cells(spec)
    summary = json.loads((ROOT / "docs" / "threats" / "results.json").read_text())
    (tmp_path / "synthetic.json").write_text(json.dumps(summary["synthetic"]))
    measured = reproduce.threat_values(tmp_path / "synthetic.json", cells)
    assert len(cells) == 50
    for cell, value in zip(cells, measured, strict=True):
        assert value is not None and abs(value - cell.published) <= 0.0005, cell


def test_unknown_name_lists_the_known_ones(capsys: pytest.CaptureFixture) -> None:
    assert reproduce.main(["no-such-table", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("Error: unknown table 'no-such-table'")
    assert all(name in err for name in NAMES)


def test_seeds_without_a_seed_override_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    text = (FIXTURE / "specs" / "tiny.toml").read_text()
    assert "[seed_override]" in text
    head, override = text.split("[seed_override]")
    one_seed = head + override[override.index("[[table]]") :]
    (tmp_path / "one-seed.toml").write_text(one_seed)
    args = ["one-seed", "--specs", str(tmp_path), "--root", str(FIXTURE), "--dry-run"]
    assert reproduce.main(args) == 0
    assert reproduce.main([*args, "--seeds", "2"]) == 2
    assert "has no [seed_override]" in capsys.readouterr().err


def test_threat_seeds_go_to_their_own_results(capsys: pytest.CaptureFixture) -> None:
    assert reproduce.main(["threats-synthetic", "--seeds", "3", "--dry-run"]) == 0
    out = capsys.readouterr().out
    for seed in (1, 2):
        assert f"study_hidden_sea.py run synthetic-segformer --seeds {seed}\n" in out
        assert f"threats.py run synthetic --seed {seed}\n" in out
        assert f"seed {seed}: writes robustseg-runs/threats/synthetic-seed{seed}.json" in out


def test_seeds_go_to_their_own_out_dirs(capsys: pytest.CaptureFixture) -> None:
    assert reproduce.main(["default", "--seeds", "3", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "  $ .venv/bin/robustseg bench\n" in out
    for seed in (1, 2):
        assert f"--seed {seed} --out robustseg-runs/default-seed{seed}" in out
        assert f"seed {seed}: writes robustseg-runs/default-seed{seed}/results.json" in out


def test_from_seed_reruns_seeds_the_table_did_not_average(capsys: pytest.CaptureFixture) -> None:
    """--from-seed S: seeds S .. S + K - 1, each overridden like any seed but the published."""
    assert reproduce.main(["default", "--from-seed", "4", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "seed 4: writes robustseg-runs/default-seed4/results.json" in out
    assert "--seed 4 --out robustseg-runs/default-seed4" in out and "seed 0:" not in out
    assert reproduce.main(["default", "--from-seed", "0", "--seeds", "2", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "seed 0: writes robustseg-runs/default/results.json" in out and "seed 1:" in out
    assert reproduce.main(["default", "--from-seed", "-1", "--dry-run"]) == 2
    assert "--from-seed -1: give a seed >= 0" in capsys.readouterr().err


def test_bad_spec_names_the_file_and_key(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    text = (FIXTURE / "specs" / "tiny.toml").read_text()
    (tmp_path / "typo.toml").write_text(text.replace("tolerance =", "tolerence ="))
    assert reproduce.main(["typo", "--specs", str(tmp_path), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "typo.toml: unknown key(s) ['tolerence']" in err


def test_table_that_does_not_parse(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "table.md").write_text((FIXTURE / "table.md").read_text().replace("0.196", "n/a"))
    args = ["tiny", "--specs", str(FIXTURE / "specs"), "--root", str(tmp_path), "--dry-run"]
    assert reproduce.main(args) == 2
    assert "row 'none', column '0.03': 'n/a' is not one number" in capsys.readouterr().err


@pytest.mark.slow
def test_rerun_compares_every_cell(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    for name in ("bench.toml", "table.md"):
        shutil.copy(FIXTURE / name, tmp_path / name)
    args = ["tiny", "--specs", str(FIXTURE / "specs"), "--root", str(tmp_path)]
    assert reproduce.main(args) == 1
    out = capsys.readouterr().out
    assert out.rstrip().endswith("reproduce tiny: 2 of 3 cells within tolerance")
    assert re.search(r"^none +clean +0\.468 +0\.\d{3} +yes$", out, re.MULTILINE), out
    assert re.search(r"^none +0\.1 +0\.685 +0\.\d{3} +no$", out, re.MULTILINE), out

    # another seed into its own out dir; the published one reused, not rerun
    assert reproduce.main([*args, "--seeds", "2", "--reuse"]) == 1
    out = capsys.readouterr().out
    assert "--reuse: " in out and "runs/tiny/results.json exists" in out
    assert (tmp_path / "runs" / "tiny-seed1" / "results.json").is_file()
    assert re.search(r"^none +0\.1 +0\.685 +0\.\d{3} \(0\.\d{3}\.\.0\.\d{3}\) +no$", out, re.M)
    # where each seed was measured, and the spread the seeds show against the claimed one
    assert re.search(r"^  measured on: .+, \d+ cores, \d+ torch threads, commit ", out, re.M), out
    spread = re.search(
        r"^measured seed spread: (\d\.\d{3}) \(.*\); the table claims (\S+)$", out, re.M
    )
    assert spread is not None and float(spread.group(2)) > 0, out
    # two seeds: the spread is half the widest min..max range of a cell (3-decimal rounding)
    ranges = [(float(a), float(b)) for a, b in re.findall(r"\((\d\.\d{3})\.\.(\d\.\d{3})\)", out)]
    assert len(ranges) == 3, out
    assert abs(float(spread.group(1)) - max(b - a for a, b in ranges) / 2) <= 0.0011, out
    assert re.search(r"reproduce tiny: \d of 3 cells within tolerance\n$", out)


def test_machine_parts_names_the_generation_and_instruction_set() -> None:
    """One model name covers several processor generations: the record says which."""
    machine = {"cpu_model": "AMD EPYC", "cpu_family": "family 26 model 2",
               "cpu_capability": "AVX512", "cpu_count": 2, "torch_threads": 1,
               "commit": "abc1234"}  # fmt: skip
    assert reproduce.machine_parts(machine) == (
        "AMD EPYC (family 26 model 2, AVX512), 2 cores, 1 torch threads",
        "abc1234",
    )
    older = {"cpu_model": "AMD EPYC", "cpu_count": 2, "torch_threads": 1}  # before the fields
    assert reproduce.machine_parts(older) == ("AMD EPYC, 2 cores, 1 torch threads", None)


def _certified_args(root: Path) -> list[str]:
    return ["tiny-certified", "--specs", str(FIXTURE / "specs"), "--root", str(root)]


def test_cells_of_several_numbers_map_to_one_key_each(capsys: pytest.CaptureFixture) -> None:
    """A cell "0.438 / 0.416" is two published numbers, each with its own results key."""
    spec = reproduce.load_spec("tiny-certified", FIXTURE / "specs")
    cells = reproduce.published_cells(spec, FIXTURE)
    none = [(c.column, c.published, c.key) for c in cells if c.row == "none"]
    assert none == [
        ("clean", 0.566, "clean"),
        ("PGD-L2 eps 0.25", 0.398, "lp@0.25"),
        ("certified mIoU R=0 / 0.1 #1", 0.438, "certified@0.25@0@certified_miou"),
        ("certified mIoU R=0 / 0.1 #2", 0.416, "certified@0.25@0.1@certified_miou"),
        ("abstain R=0.1", 0.9, "certified@0.25@0.1@abstain_rate"),
    ]
    assert {c.defense for c in cells} == {"none", "gaussian"}
    assert spec.tolerance_of("none") == 0.7 and spec.tolerance_of("gaussian (sigma 0.25)") == 0.05
    assert "tolerance ±0.05 (none ±0.7) = " in reproduce.doc_line(spec)


def test_spreads_are_measured_per_tolerance(capsys: pytest.CaptureFixture) -> None:
    """A row with a tolerance of its own gets its own spread line, and is left out of the
    spread compared with the table's tolerance."""
    spec = reproduce.load_spec("tiny-certified", FIXTURE / "specs")
    cells = reproduce.published_cells(spec, FIXTURE)
    # seed 0 the published numbers; seed 1 moves none's cells by 0.4, the other row's by 0.02
    moved = [c.published + (0.4 if c.row == "none" else 0.02) for c in cells]
    reproduce.print_spreads(spec, cells, [[c.published for c in cells], moved])
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        "measured seed spread: 0.010 (the largest distance of one seed from the 2-seed mean "
        "over the cells without their own); the table claims 0.05",
        "measured seed spread of none: 0.200; the table claims 0.7",
    ]
    reproduce.print_spreads(spec, cells, [moved])  # one seed: no spread to measure
    assert capsys.readouterr().out == ""


def test_a_column_tolerance_applies_to_the_rows_without_their_own(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """[column_tolerance] names a header: its cells (every number of a several-number cell)
    get that tolerance, except in a row with its own; a header of no table is refused."""
    spec_text = (FIXTURE / "specs" / "tiny-certified.toml").read_text()
    column = '[column_tolerance]\n"certified mIoU R=0 / 0.1" = 0.01\n\n[row_tolerance]'
    (tmp_path / "tiny-certified.toml").write_text(spec_text.replace("[row_tolerance]", column))
    spec = reproduce.load_spec("tiny-certified", tmp_path)
    cells = reproduce.published_cells(spec, FIXTURE)
    tolerances = {(c.row, c.column): spec.tolerance_of(c.row, c.header) for c in cells}
    gaussian = "gaussian (sigma 0.25)"
    assert tolerances[(gaussian, "certified mIoU R=0 / 0.1 #1")] == 0.01
    assert tolerances[(gaussian, "certified mIoU R=0 / 0.1 #2")] == 0.01
    assert tolerances[(gaussian, "clean")] == 0.05  # the table's
    assert tolerances[("none", "certified mIoU R=0 / 0.1 #2")] == 0.7  # the row's own
    assert "tolerance ±0.05 (certified mIoU R=0 / 0.1 ±0.01, none ±0.7) = " in (
        reproduce.doc_line(spec)
    )
    # seed 1 moves every cell by 0.04: the table's and the row's tolerance hold it, the column's
    moved = [c.published + 0.04 for c in cells]
    reproduce.print_spreads(spec, cells, [[c.published for c in cells], moved])
    out = capsys.readouterr().out
    assert "measured seed spread of column 'certified mIoU R=0 / 0.1': 0.020; the table " \
        "claims 0.01" in out  # fmt: skip
    assert reproduce.print_comparison(spec, cells, [moved]) == len(cells) - 2
    capsys.readouterr()
    bad = column.replace("certified mIoU R=0 / 0.1", "no such column")
    (tmp_path / "tiny-certified.toml").write_text(spec_text.replace("[row_tolerance]", bad))
    args = ["tiny-certified", "--specs", str(tmp_path), "--root", str(FIXTURE), "--dry-run"]
    assert reproduce.main(args) == 2
    assert "[column_tolerance]: ['no such column'] name no column" in capsys.readouterr().err


def test_certified_cells_that_do_not_parse(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    table = (FIXTURE / "certified_table.md").read_text()
    (tmp_path / "certified_table.md").write_text(table.replace("0.438 / 0.416", "0.438"))
    assert reproduce.main([*_certified_args(tmp_path), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "row 'none', column 'certified mIoU R=0 / 0.1': '0.438' is not 2 numbers" in err
    specs = tmp_path / "specs"
    specs.mkdir()
    spec = (FIXTURE / "specs" / "tiny-certified.toml").read_text()
    (specs / "tiny-certified.toml").write_text(spec.replace("@0.1@abstain_rate", "@0.1@abstain"))
    args = ["tiny-certified", "--specs", str(specs), "--root", str(FIXTURE), "--dry-run"]
    assert reproduce.main(args) == 2
    err = capsys.readouterr().err
    assert "'certified@0.25@0.1@abstain' is not certified@SIGMA@RADIUS@FIELD" in err
    assert "abstain_rate" in err  # the hint lists the fields
    (specs / "tiny-certified.toml").write_text(spec.replace("none = 0.7", "none = -1"))
    assert reproduce.main(args) == 2
    assert "[row_tolerance]: 'none' = -1 is not a tolerance" in capsys.readouterr().err


@pytest.mark.slow
def test_rerun_compares_certified_cells(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """A real tiny certified bench: every number of a two-number cell compared, the
    certified fields read from the results, a row's own tolerance applied."""
    for name in ("certified_bench.toml", "certified_table.md"):
        shutil.copy(FIXTURE / name, tmp_path / name)
    assert reproduce.main(_certified_args(tmp_path)) == 1
    out = capsys.readouterr().out
    assert out.rstrip().endswith("reproduce tiny-certified: 9 of 10 cells within tolerance"), out
    assert re.search(r"^none +abstain R=0\.1 +0\.900 +0\.\d{3} +yes$", out, re.M), out
    assert re.search(r"^gaussian \(sigma 0\.25\) +abstain R=0\.1 +0\.900 +0\.\d{3} +no$", out, re.M)
    results = json.loads((tmp_path / "runs" / "tiny-certified" / "results.json").read_text())
    record = next(c for c in results["certified"]
                  if c["defense"] == "none" and c["radius"] == 0.1)  # fmt: skip
    shown = re.search(r"^none +certified mIoU R=0 / 0\.1 #2 +0\.416 +(\S+) +yes$", out, re.M)
    assert shown is not None and float(shown.group(1)) == round(record["certified_miou"], 3), out


def test_measured_on_names_the_machines_that_computed_the_cells(tmp_path: Path) -> None:
    """A merged bench names the machines of its shards, not the one that merged them."""
    merger = {"cpu_model": "merger", "cpu_count": 2, "torch_threads": 2, "commit": "aaa1111"}
    shard = {**merger, "cpu_model": "shard", "torch_threads": 1, "commit": "bbb2222"}
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"machine": merger}))  # a threats.py file, or an older bench
    assert reproduce.measured_on(path) == "merger, 2 cores, 2 torch threads, commit aaa1111"
    one = {"machine": shard, "trainings": 2, "cells": 8}
    path.write_text(json.dumps({"machine": merger, "computed_on": [one]}))
    assert reproduce.measured_on(path) == "shard, 2 cores, 1 torch threads, commit bbb2222"
    older = {"machine": None, "trainings": 1, "cells": 3}
    path.write_text(json.dumps({"machine": merger, "computed_on": [one, older]}))
    assert reproduce.measured_on(path) == (
        "shard, 2 cores, 1 torch threads, commit bbb2222 (2 trainings, 8 cells); "
        "not recorded (1 trainings, 3 cells)"
    )
