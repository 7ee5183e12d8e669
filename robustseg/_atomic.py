"""Atomic file writes: a reader sees the old file or the new one, never half of one."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from robustseg.errors import RobustSegError

__all__ = [
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "make_dirs",
]


def make_dirs(path: str | os.PathLike[str]) -> Path:
    """Create the directory ``path`` (and its parents) if needed.

    Raises:
        RobustSegError: it cannot be created (read-only file system, no permission, a file
            in the way, disk full), naming ``path``.
    """
    target = Path(path)
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RobustSegError(
            f"Cannot write {target}: {exc.strerror or exc}",
            hint="check that the output directory is writable and has free space",
        ) from exc
    return target


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it into place.

    The temporary file is fsynced before ``os.replace``, so a crash (even ``kill -9``) leaves
    either the previous file or the complete new one.

    Raises:
        RobustSegError: the directory is not writable or the disk is full, naming ``path``.
    """
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise RobustSegError(
            f"Cannot write {target}: {exc.strerror or exc}",
            hint="check that the output directory exists, is writable and has free space",
        ) from exc
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp creates 0600; results are meant to be shared, so honour the umask like open().
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        write(tmp)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RobustSegError(
            f"Cannot write {target}: {exc.strerror or exc}",
            hint="check that the output directory is writable and has free space",
        ) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return target


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented JSON (NaN allowed, as Python's json writes it) atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=str) + "\n")
