"""The documentation's examples, run as a new user would run them.

Every fenced ``python`` block of ``docs/*.md`` is executed in a fresh namespace, in a
temporary working directory, except blocks preceded by a ``<!-- no-test -->`` line (long
runs or ones that need the network or CamVid). Every ``robustseg ...`` command line shown in
the docs must name a real command whose ``--help`` works and accept every ``--option`` it
uses.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from robustseg.cli.app import app

DOCS = Path(__file__).resolve().parents[2] / "docs"
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```\s*$", re.MULTILINE | re.DOTALL)
NO_TEST = "<!-- no-test -->"


def _blocks(language: str) -> list[tuple[str, int, str, bool]]:
    """(page, line, code, skipped) of every fenced block in ``language``."""
    found = []
    for page in sorted(DOCS.glob("*.md")):
        text = page.read_text(encoding="utf-8")
        for match in FENCE.finditer(text):
            if match.group(1) != language:
                continue
            before = text[: match.start()].rstrip().splitlines()
            skipped = bool(before) and before[-1].strip() == NO_TEST
            line = text.count("\n", 0, match.start()) + 1
            found.append((page.name, line, match.group(2), skipped))
    return found


PYTHON = _blocks("python")
RUN = [b for b in PYTHON if not b[3]]


def test_docs_have_tested_examples() -> None:
    pages = {page for page, *_ in RUN}
    assert {"library.md", "own-data.md", "plugins.md"} <= pages
    assert len(RUN) >= 8


@pytest.mark.parametrize(
    ("page", "line", "code"),
    [(p, n, c) for p, n, c, _ in RUN],
    ids=[f"{p}:{n}" for p, n, _, _ in RUN],
)
def test_python_example_runs(
    page: str, line: int, code: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, Any] = {"__name__": "__docs_example__"}
    exec(compile(code, f"docs/{page}:{line}", "exec"), namespace)


def _command_lines() -> list[tuple[str, str]]:
    """(page, line) of every ``robustseg ...`` line in the docs' bash/text blocks or inline."""
    lines: list[tuple[str, str]] = []
    for page in sorted(DOCS.glob("*.md")):
        if page.name == "cli.md":  # generated; checked by test_cli_reference.py
            continue
        text = page.read_text(encoding="utf-8")
        for match in FENCE.finditer(text):
            if match.group(1) not in ("bash", "sh", "console"):
                continue
            # Join shell continuation lines (a trailing backslash) into one command.
            block = re.sub(r"\\\n\s*", " ", match.group(2))
            for raw in block.splitlines():
                command = raw.split(" #", 1)[0].strip().removeprefix("$ ").strip()
                # `torchrun ... -m robustseg train ...` runs the same CLI.
                command = command.split(" -m robustseg ", 1)[-1]
                if " -m robustseg " in raw:
                    command = "robustseg " + command
                if command.startswith(("robustseg ", ".venv/bin/robustseg ")):
                    lines.append((page.name, command))
        for inline in re.findall(r"`((?:\.venv/bin/)?robustseg [^`]+)`", text):
            lines.append((page.name, inline))
    return lines


COMMANDS = _command_lines()
ROOT = typer.main.get_command(app)


def _options_of(name: str) -> set[str]:
    ctx = ROOT.context_class(ROOT, info_name="robustseg")
    command = ROOT.get_command(ctx, name)
    assert command is not None, f"`robustseg {name}` does not exist"
    opts = {"--help", "-h"}
    for param in command.params:
        opts.update(param.opts)
        opts.update(param.secondary_opts)
    return opts


def test_docs_show_commands() -> None:
    assert any("bench" in c for _, c in COMMANDS)
    assert any("attack" in c for _, c in COMMANDS)


@pytest.mark.parametrize(("page", "command"), COMMANDS, ids=[f"{p}:{c}" for p, c in COMMANDS])
def test_command_line_is_valid(page: str, command: str) -> None:
    words = shlex.split(command)[1:]
    words = [w for w in words if not w.startswith(("<", "[")) and w not in ("...", "|")]
    if not words or words[0].startswith("-"):
        result = CliRunner().invoke(app, [*words[:1], "--help"] if words else ["--help"])
        assert result.exit_code == 0, result.output
        return
    name = words[0]
    known = _options_of(name)
    for word in words[1:]:
        if word.startswith("-"):
            flag = word.split("=", 1)[0]
            assert flag in known, f"{page}: `{command}` uses {flag}, unknown to `robustseg {name}`"
    result = CliRunner().invoke(app, [name, "--help"])
    assert result.exit_code == 0, result.output
