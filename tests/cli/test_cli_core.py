"""The root CLI: --version, list, plugins, error handling, python -m robustseg."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from plugin_fixture import install_broken_plugin

from robustseg import __version__


def run_cli(*args: str, extra_path: Path | None = None, **env: str) -> subprocess.CompletedProcess:
    environ = {**os.environ, **env}
    if extra_path is not None:
        environ["PYTHONPATH"] = os.pathsep.join(
            filter(None, [str(extra_path), environ.get("PYTHONPATH")])
        )
    return subprocess.run(
        [sys.executable, "-m", "robustseg", *args],
        capture_output=True,
        text=True,
        env=environ,
        timeout=300,
    )


def test_version() -> None:
    out = run_cli("--version")
    assert out.returncode == 0
    assert out.stdout.strip() == f"robustseg {__version__}"


def test_console_script_matches_module() -> None:
    script = Path(sys.executable).with_name("robustseg")
    if not script.exists():
        pytest.skip("console script not installed in this environment")
    out = subprocess.run([str(script), "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"robustseg {__version__}"


def test_list_shows_builtins() -> None:
    out = run_cli("list")
    assert out.returncode == 0, out.stderr
    for name in ("segformer", "deeplabv3", "pspnet", "synthetic-indoor", "camvid", "pgd", "fgsm"):
        assert name in out.stdout


@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_list_kind_and_pattern() -> None:
    out = run_cli("list", "attacks", "*pgd")
    assert out.returncode == 0, out.stderr
    assert "segpgd" in out.stdout and "fgsm" not in out.stdout
    singular = run_cli("list", "attack", "fgsm")
    assert singular.returncode == 0 and "fgsm" in singular.stdout


def test_user_error_is_one_line_and_hint() -> None:
    out = run_cli("list", "atacks")
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert lines[0] == "Error: Unknown kind 'atacks'"
    assert lines[1].startswith("Hint:")
    assert "Traceback" not in out.stderr


def test_debug_shows_traceback() -> None:
    out = run_cli("--debug", "list", "atacks")
    assert out.returncode == 1
    assert "Traceback" in out.stderr and "ConfigError" in out.stderr


@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_broken_plugin_shown_while_everything_else_works(tmp_path: Path) -> None:
    site = install_broken_plugin(tmp_path / "site")
    plugins = run_cli("plugins", extra_path=site)
    assert plugins.returncode == 0, plugins.stderr
    flat = " ".join(plugins.stdout.split())
    assert "fixture-ok" in flat and "loaded" in flat
    assert "fixture-broken" in flat and "broken" in flat
    assert "robustseg-broken-plugin" in flat and "0.0.7" in flat
    assert "ModuleNotFoundError" in flat
    listing = run_cli("list", "attacks", extra_path=site)
    assert listing.returncode == 0, listing.stderr
    assert "pgd" in listing.stdout and "fixture-ok" in listing.stdout
    assert "broken plugin" in listing.stdout
    off = run_cli("plugins", extra_path=site, ROBUSTSEG_NO_PLUGINS="1")
    assert "autoload is off" in off.stdout


@pytest.mark.parametrize(
    ("args", "first"),
    [
        (["eval", "--checkpoint", "x", "--max-images", "abc"], "Invalid value for '--max-images'"),
        (["eval", "--checkpoint", "x", "--bogus"], "No such option: --bogus"),
        (["eval"], "Missing option '--checkpoint'"),
    ],
)
def test_command_line_that_does_not_parse_is_one_error_line(args: list[str], first: str) -> None:
    out = run_cli(*args)
    assert out.returncode == 1, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 2, out.stderr
    assert lines[0].startswith("Error: ") and first in lines[0]
    assert lines[1].startswith("Hint: see `") and "eval --help" in lines[1]
