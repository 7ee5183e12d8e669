"""The cache format: recorded in a new cache, held by every key, an older cache refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from bench_helpers import tiny_config
from cli_exit import cli_exit_code as exit_code

from robustseg.bench import identity as identity_module
from robustseg.bench import run_bench
from robustseg.bench.cache_format import CACHE_FORMAT, cache_format_path, found_format, open_cache
from robustseg.bench.grid import prepare
from robustseg.bench.identity import config_hash
from robustseg.errors import ConfigError


def old_cache(out: Path) -> Path:
    """An output directory as an unversioned robustseg left it: a cell, no format.json."""
    cells = out / "cache" / "cells"
    cells.mkdir(parents=True)
    (cells / "0123456789abcdef.json").write_text("{}")
    (out / "bench.json").write_text(json.dumps({"config_hash": "0123456789abcdef"}))
    return out


def test_a_new_cache_records_its_format(tmp_path: Path) -> None:
    assert found_format(tmp_path) is None
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / ".format.json.x1.tmp").write_text("{}")  # another worker's write
    assert found_format(tmp_path) is None
    assert open_cache(tmp_path) == CACHE_FORMAT
    assert json.loads(cache_format_path(tmp_path).read_text()) == {"cache_format": CACHE_FORMAT}
    assert found_format(tmp_path) == CACHE_FORMAT
    assert open_cache(tmp_path) == CACHE_FORMAT  # read again as the same format


def test_an_unversioned_cache_is_refused_in_one_line_before_anything_is_read(
    tmp_path: Path,
) -> None:
    out = old_cache(tmp_path / "old")
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    with pytest.raises(ConfigError) as caught:
        run_bench(tiny_config(out), progress=False)
    message = caught.value.message
    assert "\n" not in message
    assert message.startswith(f"Output directory {out} holds a bench cache of format 0")
    assert f"reads cache format {CACHE_FORMAT} only" in message
    assert "choose another --out" in message and f"delete {out / 'cache'}" in message
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # nothing written


def test_a_cache_of_another_format_is_refused(tmp_path: Path) -> None:
    path = cache_format_path(tmp_path)
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"cache_format": CACHE_FORMAT + 1}))
    with pytest.raises(ConfigError, match=f"holds a bench cache of format {CACHE_FORMAT + 1},"):
        open_cache(tmp_path)
    path.write_text("not json")
    with pytest.raises(ConfigError, match="Cannot read the cache format of"):
        open_cache(tmp_path)
    path.write_text(json.dumps({"cache_format": "1"}))
    with pytest.raises(ConfigError, match="Expected an integer `cache_format`"):
        open_cache(tmp_path)


def test_the_cli_refuses_an_old_cache_with_one_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = old_cache(tmp_path / "old")
    argv = ["bench", "--quick", "--out", str(out), "--no-progress", "--epochs", "1"]
    assert exit_code(argv) == 1
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1 and "holds a bench cache of format 0" in errors[0]


def test_every_key_holds_the_cache_format(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = tiny_config(tmp_path / "out")
    prep = prepare(config)
    train = prep.keys.train_hash(*prep.trainings()[0])
    cells = [prep.cell_hash(train, cell) for cell in prep.cell_plan()]
    monkeypatch.setattr(identity_module, "CACHE_FORMAT", CACHE_FORMAT + 1)
    other = prepare(config)
    other_train = other.keys.train_hash(*other.trainings()[0])
    assert other_train != train
    assert config_hash(config) != prep.config_hash
    other_cells = [other.cell_hash(train, cell) for cell in other.cell_plan()]
    assert not set(other_cells) & set(cells)  # the same training: the cells differ still
