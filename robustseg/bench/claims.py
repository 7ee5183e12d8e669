"""Atomic work claims for bench workers sharing one output directory.

A worker that wants a unit of work (a training or a cell) creates
``OUT/cache/claims/<key>.claim`` with ``os.open(O_CREAT | O_EXCL)``: exactly one creator
succeeds, on a local disk and on NFS v3+ alike. The file holds the owner (worker name, host,
pid, the process's start time, a random token, the time). The owner removes it when the
unit's result is in the cache; a result is always written before its claim is released,
so a worker that takes a claim and then finds the result cached simply lets it go.

Claims of dead workers (``kill -9``, a crashed node) are taken over:

- same host: the owner's pid no longer runs (or is a zombie, or is another process that got
  the same pid: the start time differs);
- another host: the claim's heartbeat is older than ``lease_s``. A live owner touches its
  claims every ``heartbeat_s`` (a daemon thread), so the clocks of the hosts must agree to
  well within ``lease_s`` (NTP).

A stale claim is taken over by renaming it to a unique name (atomic: one taker wins) and
checking that the renamed file is the one judged stale; then it is created afresh.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> board = ClaimBoard(Path(tempfile.mkdtemp()), worker="w1")
    >>> board.try_claim("cell-abc"), board.try_claim("cell-abc")
    (True, False)
    >>> board.release("cell-abc"); board.try_claim("cell-abc")
    True
    >>> board.close()
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import socket
import threading
import time
from pathlib import Path
from typing import Any

from robustseg.errors import ConfigError

__all__ = ["ClaimBoard", "process_alive", "process_start_time"]

logger = logging.getLogger(__name__)


def process_start_time(pid: int) -> str | None:
    """The start time of ``pid`` from ``/proc`` (Linux), or ``None`` where unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[-1].split()
    return fields[19] if len(fields) > 19 else None


def process_alive(pid: int, start: str | None = None) -> bool:
    """Whether ``pid`` runs on this host (not a zombie; the same process when ``start`` is
    given and ``/proc`` knows it).

    Args:
        pid: the process id.
        start: its start time as recorded by :func:`process_start_time`.

    Returns:
        ``False`` for a dead, zombie or reused pid.
    """
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    try:
        stat = Path(f"/proc/{pid}/stat").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return True  # no /proc: trust kill(0)
    fields = stat.rsplit(")", 1)[-1].split()
    if fields and fields[0] in ("Z", "X"):
        return False
    return not (start is not None and len(fields) > 19 and fields[19] != start)


class ClaimBoard:
    """The claims of one worker in a claims directory.

    Args:
        root: the claims directory (created when missing).
        worker: this worker's name, recorded in its claims.
        lease_s: a claim of another host whose heartbeat is older than this is stale.
        heartbeat_s: how often the held claims are touched.

    Raises:
        ConfigError: a lease that is not longer than the heartbeat.
    """

    def __init__(
        self,
        root: Path,
        *,
        worker: str,
        lease_s: float = 600.0,
        heartbeat_s: float = 30.0,
    ) -> None:
        if not heartbeat_s > 0 or not lease_s > heartbeat_s:
            raise ConfigError(
                f"Expected claim `lease_s` ({lease_s}) > `heartbeat_s` ({heartbeat_s}) > 0"
            )
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.worker = worker
        self.lease_s = lease_s
        self.heartbeat_s = heartbeat_s
        self.host = socket.gethostname()
        self.pid = os.getpid()
        self.start = process_start_time(self.pid)
        self._held: dict[str, str] = {}  # key -> token
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ paths
    def path(self, key: str) -> Path:
        """The claim file of ``key``."""
        return self.root / f"{key}.claim"

    def owner(self, key: str) -> dict[str, Any] | None:
        """The recorded owner of ``key``'s claim, or ``None`` when unclaimed or unreadable."""
        try:
            data = json.loads(self.path(key).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) else None

    # ------------------------------------------------------------------ claims
    def try_claim(self, key: str) -> bool:
        """Claim ``key``: ``True`` when this worker now holds it (taking over a stale claim).

        Raises:
            OSError: the claims directory is not writable.
        """
        for _ in range(3):
            if self._create(key):
                return True
            if not self._take_over_if_stale(key):
                return False
        return False

    def release(self, key: str) -> None:
        """Give ``key`` back (only if this worker still holds it)."""
        with self._lock:
            token = self._held.pop(key, None)
        if token is None:
            return
        owner = self.owner(key)
        if owner is not None and owner.get("token") == token:
            self.path(key).unlink(missing_ok=True)

    def held(self) -> list[str]:
        """The keys this worker holds."""
        with self._lock:
            return sorted(self._held)

    def close(self) -> None:
        """Release every held claim and stop the heartbeat."""
        for key in self.held():
            self.release(key)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    # ------------------------------------------------------------------ internals
    def _create(self, key: str) -> bool:
        token = secrets.token_hex(8)
        record = {
            "worker": self.worker,
            "host": self.host,
            "pid": self.pid,
            "start": self.start,
            "token": token,
            "time": time.time(),
        }
        path = self.path(key)
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        try:
            os.write(fd, json.dumps(record).encode("utf-8"))
            os.fsync(fd)
        finally:
            os.close(fd)
        with self._lock:
            self._held[key] = token
        self._start_heartbeat()
        return True

    def _is_stale(self, key: str, owner: dict[str, Any] | None) -> bool:
        path = self.path(key)
        try:
            age = time.time() - path.stat().st_mtime
        except FileNotFoundError:
            return False  # released meanwhile: the next create decides
        if owner is None:
            # Unreadable: a creator between O_EXCL and its write, or a torn file.
            return age > self.lease_s
        if owner.get("host") == self.host and isinstance(owner.get("pid"), int):
            start = owner.get("start")
            return not process_alive(owner["pid"], start if isinstance(start, str) else None)
        return age > self.lease_s

    def _take_over_if_stale(self, key: str) -> bool:
        owner = self.owner(key)
        if not self._is_stale(key, owner):
            return False
        path = self.path(key)
        grave = path.with_name(f"{path.name}.stale-{secrets.token_hex(6)}")
        try:
            os.rename(path, grave)
        except FileNotFoundError:
            return True  # someone else removed it: try to create it
        try:
            taken = json.loads(grave.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            taken = None
        same = (taken or {}).get("token") == (owner or {}).get("token")
        if not same:
            # Between our check and the rename another worker took it over: put it back.
            try:
                os.link(grave, path)
            except FileExistsError:
                logger.warning("claim %s changed hands during a takeover", key)
            grave.unlink(missing_ok=True)
            return False
        grave.unlink(missing_ok=True)
        logger.warning(
            "taking over the stale claim %s of %s (host %s, pid %s)",
            key,
            (owner or {}).get("worker"),
            (owner or {}).get("host"),
            (owner or {}).get("pid"),
        )
        return True

    def _start_heartbeat(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._beat, name="robustseg-claims-heartbeat", daemon=True
        )
        self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            for key in self.held():
                try:
                    os.utime(self.path(key))
                except OSError:
                    logger.warning("cannot refresh claim %s", key)
