"""Versions, source fingerprints and stable hashes: what determines a result, recorded with it."""

from __future__ import annotations

import functools
import hashlib
import inspect
import json
import os
import platform
import re
import sys
from collections.abc import Iterable
from importlib import metadata
from pathlib import Path
from typing import Any

from robustseg._atomic import json_ready

__all__ = [
    "cpu_capability",
    "cpu_family",
    "cpu_model",
    "defining_files",
    "is_release",
    "library_versions",
    "machine_info",
    "machine_line",
    "machine_summary",
    "path_digest",
    "source_commit",
    "source_digest",
    "stable_hash",
]

_PACKAGE_DIR = Path(__file__).resolve().parent

_LIBRARIES = (
    "robustseg",
    "torch",
    "torchvision",
    "transformers",
    "segmentation-models-pytorch",
    "timm",
    "numpy",
    "torchattacks",
)


def library_versions() -> dict[str, str | None]:
    """Installed versions of robustseg and the libraries its results depend on."""
    versions: dict[str, str | None] = {}
    for name in _LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def machine_info() -> dict[str, Any]:
    """The machine and the checkout a result was measured on (for reports, never for hashes).

    ``cpu_model`` is the processor's name (float kernels, so the last digits of a result,
    differ between processors); ``cpu_family`` its generation where the name does not tell
    it (one name, e.g. "AMD EPYC", covers several); ``cpu_capability`` the instruction set
    torch's CPU kernels dispatch to; ``commit`` the git commit robustseg runs from
    (``+dirty`` with uncommitted changes to tracked files; ``None`` outside a git checkout).
    """
    import os

    import torch

    info: dict[str, Any] = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.machine(),
        "cpu_model": cpu_model(),
        "cpu_family": cpu_family(),
        "cpu_capability": cpu_capability(),
        "commit": source_commit(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.is_available(),
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def machine_summary(machine: dict[str, Any]) -> str:
    """One line of a :func:`machine_info` record: ``"PROCESSOR (GENERATION, ISA), N cores,
    T torch threads"`` and the GPU where there is one (older records name no generation or
    instruction set; the commit is left to the caller)."""
    cpu = machine.get("cpu_model") or machine.get("processor") or "processor not recorded"
    if detail := [machine[k] for k in ("cpu_family", "cpu_capability") if machine.get(k)]:
        cpu = f"{cpu} ({', '.join(detail)})"
    threads = machine.get("torch_threads", "?")
    line = f"{cpu}, {machine.get('cpu_count', '?')} cores, {threads} torch threads"
    return f"{line}, {machine['gpu']}" if machine.get("gpu") else line


def machine_line(machine: dict[str, Any] | None) -> str:
    """:func:`machine_summary` and the record's commit (``"..., commit abc1234"``, ``commit
    not recorded`` without one); ``"not recorded"`` for no record (``None`` or empty)."""
    if not machine:
        return "not recorded"
    return f"{machine_summary(machine)}, commit {machine.get('commit') or 'not recorded'}"


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> dict[str, str]:
    """``/proc/cpuinfo``'s fields, the first value of each key (the first processor's);
    empty where there is no such file. Read once per process (callers must not mutate it)."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                key, _, value = line.partition(":")
                if value.strip():
                    fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    return fields


def cpu_model() -> str:
    """The processor's model name (Linux: ``/proc/cpuinfo``), else the platform's word for it."""
    fields = _cpuinfo()
    for key in ("model name", "Model", "Hardware"):
        if fields.get(key):
            return fields[key]
    return platform.processor() or platform.machine()


def cpu_family() -> str | None:
    """The x86 processor's generation as ``/proc/cpuinfo`` numbers it (``"family 26 model
    2"``); ``None`` where it does not (other architectures, other systems)."""
    fields = _cpuinfo()
    family, model = fields.get("cpu family"), fields.get("model")
    return f"family {family} model {model}" if family and model else None


def cpu_capability() -> str:
    """The instruction set torch's CPU kernels dispatch to (``"AVX512"``, ``"AVX2"``,
    ``"DEFAULT"``, ...): two processors that differ in it round differently."""
    import torch

    return str(torch.backends.cpu.get_cpu_capability())


@functools.lru_cache(maxsize=1)
def source_commit() -> str | None:
    """The short git commit of the checkout robustseg is imported from, ``+dirty`` when
    tracked files differ from it; ``None`` for an installed copy (no git) or without git."""
    import subprocess

    def git(*args: str) -> str:
        done = subprocess.run(
            ["git", "-C", str(_PACKAGE_DIR), *args],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
        return done.stdout.strip()

    try:
        root = Path(git("rev-parse", "--show-toplevel")).resolve()
        if root != _PACKAGE_DIR.parent:  # robustseg inside some other repository
            return None
        commit = git("rev-parse", "--short=7", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "")


def stable_hash(obj: Any, length: int = 16) -> str:
    """A short SHA-256 hex digest of ``obj``'s canonical JSON.

    Canonical: keys sorted, no whitespace, values as :func:`robustseg._atomic.json_ready`
    makes them (tuples equal lists, paths are POSIX strings, NaN and infinities are
    ``null``, floats in their shortest exact form); a value that is not JSON is refused.
    The bench's cache keys and the engine's resume check both use it.

    Raises:
        TypeError: ``obj`` holds a value that is not JSON.

    Example:
        >>> stable_hash({"b": (1, 2.5), "a": None}) == stable_hash({"a": None, "b": [1, 2.5]})
        True
    """
    text = json.dumps(json_ready(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:length]


@functools.lru_cache(maxsize=1)
def is_release() -> bool:
    """Whether the imported robustseg is a released build (its version alone identifies it).

    It is not when the version carries ``.dev`` or a ``+local`` part, when robustseg is
    imported from a source tree or an editable/local-directory install, or when the
    installed distribution's files are not the ones imported.
    """
    try:
        dist = metadata.distribution("robustseg")
    except metadata.PackageNotFoundError:
        return False
    if re.search(r"(\.dev|\+)", dist.version):
        return False
    direct_url = dist.read_text("direct_url.json")
    if direct_url and '"dir_info"' in direct_url:
        return False
    if dist.read_text("RECORD") is None:
        return False  # an egg-info in a source tree
    located = Path(str(dist.locate_file("robustseg/__init__.py"))).resolve()
    return located == _PACKAGE_DIR / "__init__.py"


def defining_files(obj: Any) -> list[Path]:
    """The source files that define ``obj``: its module, and for a class (or an instance)
    the modules of its bases, kept to robustseg and to ``obj``'s own top-level package.

    Example:
        >>> from robustseg.attacks.pgd import PGD
        >>> sorted(p.name for p in defining_files(PGD))
        ['base.py', 'pgd.py']
    """
    target = obj if inspect.isclass(obj) or inspect.isfunction(obj) else type(obj)
    owner = (getattr(target, "__module__", "") or "").split(".")[0]
    chain = inspect.getmro(target) if inspect.isclass(target) else (target,)
    files: list[Path] = []
    for item in chain:
        module = sys.modules.get(getattr(item, "__module__", "") or "")
        top = (getattr(module, "__name__", "") or "").split(".")[0]
        path = getattr(module, "__file__", None)
        if path and top in ("robustseg", owner) and Path(path).resolve() not in files:
            files.append(Path(path).resolve())
    return files


def source_digest(files: Iterable[Path]) -> str:
    """A digest of the contents of source files, named relative to their package.

    For robustseg's own files of a release build (:func:`is_release`) the version stands
    for the source and the file is not read.
    """
    parts: dict[str, str] = {}
    for file in sorted({Path(f).resolve() for f in files}):
        inside = file.is_relative_to(_PACKAGE_DIR)
        name = f"robustseg/{file.relative_to(_PACKAGE_DIR).as_posix()}" if inside else file.name
        if inside and is_release():
            parts[name] = "release"
        else:
            parts[name] = _file_digest(str(file), *_stat_key(file))
    return stable_hash(parts)


def path_digest(path: str | os.PathLike[str]) -> str | None:
    """A content digest of a local file or directory (every file in it, by relative name),
    or ``None`` when ``path`` is not an existing local path."""
    target = Path(path)
    try:
        if target.is_file():
            return _file_digest(str(target.resolve()), *_stat_key(target))
        if not target.is_dir():
            return None
    except OSError:
        return None
    parts = {
        f.relative_to(target).as_posix(): _file_digest(str(f.resolve()), *_stat_key(f))
        for f in sorted(target.rglob("*"))
        if f.is_file()
    }
    return stable_hash(parts)


def _stat_key(file: Path) -> tuple[int, int]:
    stat = file.stat()
    return stat.st_size, stat.st_mtime_ns


@functools.lru_cache(maxsize=4096)
def _file_digest(path: str, size: int, mtime_ns: int) -> str:
    # size and mtime are part of the cache key only: an edited file is read again.
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]
