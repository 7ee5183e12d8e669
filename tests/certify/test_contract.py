"""Certifiers: the contract (robustseg.testing.contract_certifiers) over every CERTIFIERS entry,
the registry's listing, and a certifier plugin found by its entry point."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from robustseg import CERTIFIERS
from robustseg.cli.app import app
from robustseg.registry import REGISTRIES, Registry
from robustseg.testing.contract_certifiers import *  # noqa: F403  (the contract's tests)
from robustseg.testing.contract_certifiers import CERTIFIER_NAMES

PLUGIN = '''
from robustseg.certify import SegCertify

class Bonferroni(SegCertify):
    """SegCertify with Bonferroni's correction."""

    name = "fixture-bonferroni"

    def __init__(self, *, sigma: float = 0.25, n0: int = 10, n: int = 100) -> None:
        super().__init__(sigma=sigma, n0=n0, n=n, correction="bonferroni")
'''


def test_segcertify_is_registered_and_listed() -> None:
    assert "segcertify" in CERTIFIER_NAMES
    assert CERTIFIERS.group == "robustseg.certifiers"
    assert REGISTRIES["certifiers"] is CERTIFIERS
    out = CliRunner().invoke(app, ["list", "certifiers"])
    assert out.exit_code == 0 and "segcertify" in out.output


@pytest.fixture
def certifier_plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    (tmp_path / "fixture_certifier.py").write_text(PLUGIN, encoding="utf-8")
    info = tmp_path / "fixture_certifier-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: fixture-certifier\nVersion: 0.1\n", encoding="utf-8"
    )
    (info / "entry_points.txt").write_text(
        "[robustseg.certifiers]\nfixture-bonferroni = fixture_certifier:Bonferroni\n",
        encoding="utf-8",
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv("ROBUSTSEG_NO_PLUGINS", raising=False)
    importlib.invalidate_caches()
    yield tmp_path
    sys.modules.pop("fixture_certifier", None)


def test_a_certifier_plugin_is_found_by_its_entry_point(certifier_plugin: Path) -> None:
    fresh = Registry("certifiers", singular="certifier", builtins=CERTIFIERS._builtin_modules)
    assert "fixture-bonferroni" in fresh.list()
    entry = fresh.entry("fixture-bonferroni")
    assert entry.source == "fixture-certifier" and entry.version == "0.1"
    assert [(p.group, p.status) for p in fresh.plugins()] == [("robustseg.certifiers", "loaded")]
    assert fresh.create("fixture-bonferroni", n=50).describe()["correction"] == "bonferroni"
