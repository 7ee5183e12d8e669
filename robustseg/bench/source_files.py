"""Which source files define a component, for the cache keys of :mod:`robustseg.bench.identity`.

A component (a model entry, a defense, an attack, a distance) is keyed on the digest of its
defining files and of the robustseg modules they import from their own sub-package; every
training and cell is also keyed on the shared pipeline's source (engine, datasets,
metrics, the bench's splits). Source files are read only when robustseg is not a release
build (see :func:`robustseg._provenance.source_digest`).
"""

from __future__ import annotations

import functools
import inspect
import sys
from pathlib import Path
from typing import Any

from robustseg._provenance import defining_files, source_digest

__all__ = ["component_files", "dataset_source", "pipeline_digest"]

_ROOT = Path(__file__).resolve().parents[1]
#: The shared code every training and cell runs through (relative to the package).
_PIPELINE = ("engine", "datasets", "metrics.py", "seeding.py", "_modes.py", "bench/splits.py")


@functools.lru_cache(maxsize=1)
def _pipeline_files() -> tuple[Path, ...]:
    files: list[Path] = []
    for part in _PIPELINE:
        path = _ROOT / part
        files += sorted(path.rglob("*.py")) if path.is_dir() else [path]
    return tuple(files)


def pipeline_digest() -> str:
    """The digest of the shared pipeline's source (see :func:`source_digest`)."""
    return source_digest(_pipeline_files())


def component_files(*objects: Any) -> list[Path]:
    """The defining files of ``objects`` and of the robustseg modules they import from their
    own sub-package (``pgd.py`` -> ``attacks/losses.py``, ``attacks/_steps.py``, ...).

    Args:
        objects: components (classes, instances, functions); ``None`` entries are skipped.

    Returns:
        The files, each once.
    """
    seen: list[Path] = []
    pending = [f for obj in objects if obj is not None for f in defining_files(obj)]
    while pending:
        file = pending.pop()
        if file in seen:
            continue
        seen.append(file)
        pending += _sibling_imports(file)
    return seen


@functools.lru_cache(maxsize=512)
def _sibling_imports(file: Path) -> tuple[Path, ...]:
    if not file.is_relative_to(_ROOT) or file.name == "__init__.py":
        return ()  # only robustseg's own modules are followed
    module = sys.modules.get(".".join(file.relative_to(_ROOT.parent).with_suffix("").parts))
    if module is None or not module.__name__.startswith("robustseg."):
        return ()
    package = module.__name__.rsplit(".", 1)[0] + "."
    found: list[Path] = []
    for value in vars(module).values():
        name = value.__name__ if inspect.ismodule(value) else getattr(value, "__module__", None)
        if not isinstance(name, str) or not name.startswith(package):
            continue
        other = _module_file(sys.modules.get(name))
        if other is not None and other.name != "__init__.py" and other != file:
            found.append(other)
    return tuple(found)


def _module_file(module: Any) -> Path | None:
    path = getattr(module, "__file__", None)
    return Path(path).resolve() if isinstance(path, str) else None


def dataset_source(name: str) -> str | None:
    """The digest of the source of dataset ``name`` outside the shared pipeline (a plugin's
    files, and the robustseg modules they import from their own sub-package), or ``None``
    when every file is in the pipeline's digest already (the built-ins)."""
    from robustseg.registry import DATASETS

    pipeline = set(_pipeline_files())
    files = [f for f in component_files(DATASETS.get(name)) if f not in pipeline]
    return source_digest(files) if files else None
