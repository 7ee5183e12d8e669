"""``robustseg --help`` and ``--version`` stay fast: the entry point imports no torch.

Each command imports its heavy dependencies (torch, pydantic, the bench) inside the command
function, so that printing the help or the version costs only typer and the registry.
"""

from __future__ import annotations

import json
import subprocess
import sys

#: Modules whose import costs seconds (torch) or a large part of a second (pydantic).
HEAVY = ("torch", "pydantic", "transformers", "segmentation_models_pytorch")


def _heavy_modules_after(code: str) -> list[str]:
    report = f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))"
    probe = f"{code}\nimport json, sys\n{report}"
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=120
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_the_entry_point_imports_no_torch() -> None:
    assert _heavy_modules_after("import robustseg.cli.app") == []


def test_help_and_version_import_no_torch() -> None:
    for argv in (["--help"], ["--version"]):
        code = (
            "from robustseg.cli import main\n"
            "try:\n"
            f"    main({argv!r})\n"
            "except SystemExit:\n"
            "    pass"
        )
        assert _heavy_modules_after(code) == [], argv


def test_the_engine_package_loads_torch_only_when_a_name_is_used() -> None:
    assert _heavy_modules_after("import robustseg.engine.config") == ["pydantic"]
    assert "torch" in _heavy_modules_after("from robustseg.engine import evaluate")
