"""Every bench config shipped in benchmarks/ reads as a valid BenchConfig (the reproduce specs
in benchmarks/reproduce/ are not bench configs; tests/benchmarks/test_reproduce.py reads them)."""

from __future__ import annotations

from pathlib import Path

import pytest

from robustseg.bench.config_file import load_config

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted(
    p
    for p in (ROOT / "benchmarks").rglob("*.toml")
    if p.relative_to(ROOT / "benchmarks").parts[0] != "reproduce"
)


def test_the_benchmarks_ship_bench_configs() -> None:
    assert len(CONFIGS) >= 3, CONFIGS


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_a_shipped_bench_config_loads(path: Path) -> None:
    config = load_config(path)
    assert config.models and config.defenses and config.eps
