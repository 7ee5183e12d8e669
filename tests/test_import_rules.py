"""Import rules between robustseg's packages, checked on every run.

- No package imports another package's private (``_underscored``) module: what another
  package needs is public, or lives with its one owner.
- ``robustseg.models`` never imports ``robustseg.engine`` (model building and checkpoints
  live in models; the engine builds on them).
- The packages stand on floors (:data:`FLOORS`): a package imports only from its own floor
  or below, so no arrow runs up a floor and no two packages import each other. A new
  package must be given its floor here.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import robustseg

PACKAGE = Path(robustseg.__file__).resolve().parent


def _imports() -> Iterator[tuple[str, int, str]]:
    """``(file relative to robustseg/, line, imported module)`` of every absolute import."""
    for path in sorted(PACKAGE.rglob("*.py")):
        relative = path.relative_to(PACKAGE).as_posix()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                yield relative, node.lineno, node.module
                for alias in node.names:
                    yield relative, node.lineno, f"{node.module}.{alias.name}"
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    yield relative, node.lineno, alias.name


#: robustseg's packages from the bottom up; floor 0 is the plumbing (the registry package
#: and the top-level modules: errors, validation, seeding, metrics, ...).
FLOORS = (
    ("registry",),
    ("datasets",),
    ("models",),
    ("attacks",),
    ("defenses",),
    ("engine",),
    # certificates / evaluate corruptions / deployment files / single runs / run dirs
    ("certify", "corruptions", "export", "inspection", "rundir"),
    ("bench",),
    ("report",),
    ("cli", "testing"),
)


def _floor(package: str | None) -> int:
    for level, packages in enumerate(FLOORS):
        if package in packages:
            return level
    return 0


def test_no_import_runs_up_a_floor() -> None:
    subpackages = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    assert subpackages == {name for floor in FLOORS for name in floor}, "give it a floor"
    found = []
    for relative, line, module in _imports():
        parts = module.split(".")
        source = "cli" if relative == "__main__.py" else _package_of(relative)  # python -m
        if parts[0] != "robustseg" or len(parts) < 2 or parts[1] == source:
            continue
        target = parts[1] if parts[1] in subpackages else None
        if _floor(target) > _floor(source):
            found.append(f"robustseg/{relative}:{line} imports {module}")
    assert sorted(set(found)) == []


def _package_of(relative: str) -> str | None:
    parts = relative.split("/")
    return parts[0] if len(parts) > 1 else None


def test_no_private_module_is_imported_from_another_package() -> None:
    found = []
    for relative, line, module in _imports():
        parts = module.split(".")
        if parts[0] != "robustseg" or len(parts) < 3 or parts[1].startswith("_"):
            continue
        private = any(p.startswith("_") and not p.startswith("__") for p in parts[2:])
        if private and parts[1] != _package_of(relative):
            found.append(f"robustseg/{relative}:{line} imports {module}")
    assert sorted(set(found)) == []


def test_models_never_import_the_engine() -> None:
    found = [
        f"robustseg/{relative}:{line} imports {module}"
        for relative, line, module in _imports()
        if relative.startswith("models/") and module.startswith("robustseg.engine")
    ]
    assert found == []
