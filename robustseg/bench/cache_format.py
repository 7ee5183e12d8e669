"""The version of the bench cache's format, kept in ``OUT/cache/format.json``.

Before 1.0 the bench reads one cache format: the current one. A cache written by another
format (or by a robustseg from before formats were versioned, which wrote no
``format.json``: format 0) is refused with one line naming the directory, the format found
and the one expected, never reinterpreted or partly reused. The version is also part of
every cache key and of the config hash (:mod:`robustseg.bench.identity`), so the keys of a
new format never collide with those of an old one.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> out = Path(tempfile.mkdtemp())
    >>> open_cache(out) == CACHE_FORMAT  # a new directory gets the current format
    True
    >>> open_cache(out) == CACHE_FORMAT  # and is read again as it
    True
"""

from __future__ import annotations

import json
from pathlib import Path

from robustseg._atomic import atomic_write_json
from robustseg.errors import ConfigError

__all__ = ["CACHE_FORMAT", "UNVERSIONED", "cache_format_path", "found_format", "open_cache"]

#: The cache format this robustseg reads and writes. Raise it with every change of what a
#: cache key holds or of what a cached file contains.
CACHE_FORMAT = 1
#: The format of a cache without ``format.json`` (written before formats were versioned).
UNVERSIONED = 0
_POLICY_HINT = (
    "before 1.0 the bench reads one cache format (docs/bench.md, 'Compatibility before 1.0')"
)


def cache_format_path(root: Path) -> Path:
    """Where the format of the cache of the output directory ``root`` is recorded."""
    return Path(root) / "cache" / "format.json"


def found_format(root: Path) -> int | None:
    """The format of the cache in ``root``: ``None`` when there is no cache yet,
    :data:`UNVERSIONED` for a cache without ``format.json``.

    Raises:
        ConfigError: ``format.json`` is unreadable or holds no integer ``cache_format``.
    """
    path = cache_format_path(root)
    if not path.is_file():
        cache = path.parent
        # A temporary file (".format.json.*.tmp") is another worker recording the format.
        cached = cache.is_dir() and any(not p.name.startswith(".") for p in cache.iterdir())
        return UNVERSIONED if cached else None
    try:
        value = json.loads(path.read_text(encoding="utf-8")).get("cache_format")
    except (OSError, ValueError, AttributeError) as exc:
        raise ConfigError(
            f"Cannot read the cache format of {Path(root)} from {path}: {exc}; "
            f"choose another --out, or delete {path.parent} to recompute",
            hint=_POLICY_HINT,
        ) from None
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(
            f"Expected an integer `cache_format` in {path}, but got {value!r}; "
            f"choose another --out, or delete {path.parent} to recompute",
            hint=_POLICY_HINT,
        )
    return value


def open_cache(root: Path) -> int:
    """Check that the cache of ``root`` has the current format (recording it in a new one).

    Call it before the cache is read or written.

    Args:
        root: the bench's output directory (``--out``).

    Returns:
        :data:`CACHE_FORMAT`.

    Raises:
        ConfigError: the cache was written by another format (one line: the directory,
            the format found and the one expected, and how to proceed).
    """
    found = found_format(root)
    if found is None:
        atomic_write_json(cache_format_path(root), {"cache_format": CACHE_FORMAT})
    elif found != CACHE_FORMAT:
        cache = cache_format_path(root).parent
        raise ConfigError(
            f"Output directory {Path(root)} holds a bench cache of format {found}, but this "
            f"robustseg reads cache format {CACHE_FORMAT} only: choose another --out, or "
            f"delete {cache} to recompute (and pass --overwrite to replace its reports)",
            hint=_POLICY_HINT,
        )
    return CACHE_FORMAT
