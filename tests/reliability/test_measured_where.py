"""Every results file names where it was measured: the processor's model and the commit."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from robustseg import _provenance
from robustseg._provenance import (
    cpu_capability,
    cpu_family,
    cpu_model,
    machine_info,
    source_commit,
)

ROOT = Path(__file__).resolve().parents[2]


def test_machine_info_names_the_processor_and_the_commit() -> None:
    info = machine_info()
    assert info["cpu_model"] == cpu_model() and info["cpu_model"]
    assert info["commit"] == source_commit()
    assert info["cpu_family"] == cpu_family() and info["cpu_capability"] == cpu_capability()


def test_cpu_family_reads_proc_cpuinfo() -> None:
    """The generation of the first processor: one model name covers several generations."""
    cpuinfo = Path("/proc/cpuinfo")
    if not cpuinfo.is_file():
        pytest.skip("no /proc/cpuinfo on this system")
    text = cpuinfo.read_text()
    family = re.search(r"^cpu family\s*:\s*(\S+)", text, flags=re.MULTILINE)
    model = re.search(r"^model\s*:\s*(\S+)", text, flags=re.MULTILINE)
    if not (family and model):
        assert cpu_family() is None  # not an x86 /proc/cpuinfo
    else:
        assert cpu_family() == f"family {family.group(1)} model {model.group(1)}"


def test_cpu_capability_is_torchs_dispatch_level() -> None:
    import torch

    capability = cpu_capability()
    assert capability and capability == torch.backends.cpu.get_cpu_capability()


def test_cpu_model_reads_proc_cpuinfo() -> None:
    cpuinfo = Path("/proc/cpuinfo")
    if not cpuinfo.is_file():
        pytest.skip("no /proc/cpuinfo on this system")
    names = re.findall(r"^model name\s*:\s*(.+)$", cpuinfo.read_text(), flags=re.MULTILINE)
    if not names:
        pytest.skip("/proc/cpuinfo names no model here")
    assert cpu_model() == names[0].strip()


def test_source_commit_is_the_checkouts_head() -> None:
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short=7", "HEAD"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    commit = source_commit()
    assert commit is not None and commit.split("+")[0] == head


def test_source_commit_outside_a_checkout_is_none(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    package = tmp_path / "robustseg"
    package.mkdir()
    monkeypatch.setattr(_provenance, "_PACKAGE_DIR", package)
    source_commit.cache_clear()
    try:
        assert source_commit() is None
    finally:
        source_commit.cache_clear()
