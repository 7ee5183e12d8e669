"""Atomic file writes: a reader sees the old file or the new one, never half of one."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path, PurePath
from typing import Any

from robustseg.errors import RobustSegError

__all__ = [
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "json_ready",
    "json_text",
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


def json_ready(obj: Any) -> Any:
    """``obj`` as plain JSON values, following the library's one policy for JSON.

    Every JSON file robustseg writes, and every hash it computes, goes through this:

    - non-finite floats (NaN, +-inf) become ``null``: the files are standard JSON that any
      parser (browsers, ``jq``) reads;
    - tuples become lists, paths become POSIX strings, NumPy and torch scalars and arrays
      become numbers and lists, torch dtypes and devices become their names
      (``"torch.float32"``, ``"cuda:0"``), mapping keys become strings;
    - anything else is refused (never written as its ``str()`` or ``repr()``).

    Raises:
        TypeError: a value of another type, naming the type and where it sits (the key
            path from the top, e.g. ``value['model']['kwargs']['net']``).

    Example:
        >>> json_ready({"eps": (0.01, float("nan")), "out": PurePath("r")})
        {'eps': [0.01, None], 'out': 'r'}
    """
    return _ready(obj, "value")


def _ready(obj: Any, where: str) -> Any:
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _ready(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_ready(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, PurePath):
        return obj.as_posix()
    library = type(obj).__module__.split(".")[0]
    if library == "torch" and type(obj).__name__ in ("dtype", "device"):
        return str(obj)
    tolist = getattr(obj, "tolist", None)  # NumPy / torch scalars and arrays
    if callable(tolist) and library in ("numpy", "torch"):
        return _ready(tolist(), where)
    raise TypeError(
        f"Expected JSON-serialisable values, but {where} is a {type(obj).__name__}: {obj!r}"
    )


def json_text(obj: Any, *, indent: int | None = None) -> str:
    """``obj`` as standard JSON text with sorted keys (see :func:`json_ready`).

    Args:
        obj: the value (checkpoint metadata, a metrics record, a results document).
        indent: as for :func:`json.dumps` (``None``: one line).

    Returns:
        The JSON text.

    Raises:
        TypeError: ``obj`` holds a value that is not JSON, naming where it sits.

    Example:
        >>> json_text({"b": (1, float("inf")), "a": PurePath("r")})
        '{"a": "r", "b": [1, null]}'
    """
    return json.dumps(json_ready(obj), indent=indent, sort_keys=True, allow_nan=False)


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented standard JSON atomically (see :func:`json_ready`).

    Raises:
        TypeError: ``obj`` holds a value that is not JSON (see :func:`json_ready`).
        RobustSegError: the file cannot be written, naming ``path``.
    """
    text = json.dumps(json_ready(obj), indent=2, allow_nan=False)
    return atomic_write_text(path, text + "\n")
