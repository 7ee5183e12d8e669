"""Content digests of the files robustseg writes: how each is computed, recorded and checked.

Every digest is a SHA-256, written as 64 hex digits. Two kinds are recorded:

- **a record's own digest**: a JSON record robustseg writes (a cell's ``.json``, a
  training's ``done.json``, a checkpoint's or a fitted state's ``.json`` sidecar) carries
  ``"record_sha256"``, the SHA-256 of :func:`~robustseg._atomic.json_text` of the record
  without that key (:func:`sign`). Editing any value by hand changes the text, so
  :func:`record_verdict` tells the edit from the record as written;
- **a binary file's digest**, recorded where the file's reader looks: in the JSON that
  accompanies it (a cell's ``.npy`` and images in the cell's ``.json``), or inside the file
  itself when it has a place for it (a safetensors header, an ``.npz`` member).

A check has three outcomes (:class:`Verdict`): intact, no digest recorded (a file written
before robustseg recorded digests), or a mismatch (damaged or edited). The callers decide
what each means: the bench recomputes a cache entry that is not intact, a file given by the
user is refused on a mismatch and loaded as before when no digest is recorded.

A digest detects damage and edits, not forgery: anyone can compute a SHA-256, so a crafted
file with a matching digest still goes through every other check of its reader.

Hashing a big file is not free, so :func:`once_per_version` remembers the result for each
version of a file (its device, inode, size and modification and change times) in this
process: a checkpoint read several times is hashed once.

Example:
    >>> record = sign({"num_images": 6, "seconds": 1.5})
    >>> record_verdict(record) is Verdict.INTACT
    True
    >>> record_verdict({**record, "num_images": 7}) is Verdict.MISMATCH
    True
    >>> record_verdict({"num_images": 6}) is Verdict.UNRECORDED
    True
"""

from __future__ import annotations

import enum
import hashlib
import logging
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from robustseg._atomic import json_ready, json_text

__all__ = [
    "DIGEST_KEY",
    "Verdict",
    "file_sha256",
    "once_per_version",
    "record_verdict",
    "sha256_hex",
    "sign",
    "unsigned",
    "warn_once",
]

#: The key of a JSON record's own digest.
DIGEST_KEY = "record_sha256"
_CHUNK = 1 << 20
_MEMO_LIMIT = 4096
_T = TypeVar("_T")
_memo: dict[tuple[Any, ...], Any] = {}
_warned: set[tuple[Any, ...]] = set()


class Verdict(enum.Enum):
    """The outcome of checking a file against its recorded digest."""

    #: The content is the one the digest was recorded for.
    INTACT = "intact"
    #: No digest is recorded (the file was written before robustseg recorded digests).
    UNRECORDED = "unrecorded"
    #: The content differs from the one the digest was recorded for.
    MISMATCH = "mismatch"

    def describe(self) -> str:
        """The verdict as the end of a sentence that starts with the file's name."""
        return {
            Verdict.INTACT: "matches its recorded digest",
            Verdict.UNRECORDED: "has no recorded digest (written before robustseg recorded "
            "digests), so its content cannot be verified",
            Verdict.MISMATCH: "does not match its recorded digest (the file was damaged or "
            "edited after robustseg wrote it)",
        }[self]


def sha256_hex(*parts: bytes | bytearray | memoryview) -> str:
    """The SHA-256 of ``parts`` one after the other, as hex.

    Example:
        >>> sha256_hex(b"ab") == sha256_hex(b"a", b"b")
        True
    """
    digest = hashlib.sha256()
    for part in parts:
        digest.update(part)
    return digest.hexdigest()


def _version(path: Path) -> tuple[int, ...] | None:
    """What identifies the content of ``path`` without reading it (``None``: no file)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def once_per_version(path: str | os.PathLike[str], tag: str, compute: Callable[[], _T]) -> _T:
    """``compute()``, remembered for this version of the file ``path`` under ``tag``.

    A version is the file's device, inode, size, modification and change time: writing
    the file (in place or by renaming another over it) makes a new version. A result is
    only remembered when the file did not change while it was computed.
    """
    target = Path(path)
    before = _version(target)
    key = (os.fspath(target), tag, before)
    if before is not None and key in _memo:
        return _memo[key]
    value = compute()
    if before is not None and _version(target) == before:
        if len(_memo) >= _MEMO_LIMIT:
            _memo.clear()
        _memo[key] = value
    return value


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The SHA-256 of the bytes of the file ``path`` (once per version of the file).

    Raises:
        OSError: the file cannot be read.
    """

    def compute() -> str:
        digest = hashlib.sha256()
        with open(path, "rb") as handle:
            while chunk := handle.read(_CHUNK):
                digest.update(chunk)
        return digest.hexdigest()

    return once_per_version(path, "sha256", compute)


def unsigned(record: Mapping[str, Any]) -> dict[str, Any]:
    """``record`` without its own digest."""
    return {k: v for k, v in record.items() if k != DIGEST_KEY}


def _record_digest(record: Mapping[str, Any]) -> str:
    return sha256_hex(json_text(unsigned(record)).encode("utf-8"))


def sign(record: Mapping[str, Any]) -> dict[str, Any]:
    """``record`` as JSON values (:func:`~robustseg._atomic.json_ready`) with its own digest
    under :data:`DIGEST_KEY` (replacing one it had).

    Raises:
        TypeError: ``record`` holds a value that is not JSON, naming where it sits.
    """
    ready: dict[str, Any] = json_ready(unsigned(record))
    return {**ready, DIGEST_KEY: _record_digest(ready)}


def record_verdict(record: Mapping[str, Any]) -> Verdict:
    """Whether ``record`` (as read from its JSON file) is the record that was signed."""
    recorded = record.get(DIGEST_KEY)
    if recorded is None:
        return Verdict.UNRECORDED
    try:
        return Verdict.INTACT if recorded == _record_digest(record) else Verdict.MISMATCH
    except TypeError:  # not JSON values: cannot be what json.loads read from a signed file
        return Verdict.MISMATCH


def warn_once(logger: logging.Logger, path: str | os.PathLike[str], message: str) -> None:
    """Log ``message`` as a warning the first time it is said of this version of ``path``."""
    key = (os.fspath(path), _version(Path(path)), message)
    if key not in _warned:
        _warned.add(key)
        logger.warning("%s", message)
