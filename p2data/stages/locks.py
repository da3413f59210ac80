"""A lock file per output folder, so two builds never write into one scene folder at once.

The lock holds who took it (pid, host, time). A lock whose process is gone (same host, pid
not running) is stale and taken over with a warning; a lock of another host is never
guessed to be stale: the error says whose it is and how to remove it.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger(__name__)


class OutputLocked(RuntimeError):
    """Another build holds the output folder."""


def _holder(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _stale(path: Path, holder: dict | None) -> bool:
    if holder is None:
        # Being written this instant, or left half-written by a crash: stale once old.
        try:
            return time.time() - path.stat().st_mtime > 30
        except FileNotFoundError:
            return True
    return holder.get("host") == socket.gethostname() and not _alive(int(holder.get("pid", -1)))


@contextmanager
def output_lock(folder: Path, name: str = ".build.lock", wait_s: float = 0.0) -> Iterator[Path]:
    """Hold ``folder/name`` for the duration of the block.

    Args:
        wait_s: how long to wait for another holder to finish before giving up (0: fail at
            once).

    Raises:
        OutputLocked: another live build holds the lock (the message says which).
    """
    path = Path(folder) / name
    me = {"pid": os.getpid(), "host": socket.gethostname(),
          "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder = _holder(path)
            if _stale(path, holder):
                log.warning("%s: taking over a stale lock (%s)", path, holder)
                path.unlink(missing_ok=True)
                continue
            if time.monotonic() < deadline:
                time.sleep(0.2)
                continue
            who = (f"pid {holder.get('pid')} on {holder.get('host')} since {holder.get('since')}"
                   if holder else "a build that is starting")
            raise OutputLocked(
                f"{folder}: another build is writing here ({who}, lock {path}); wait for it "
                "to finish, or delete the lock file if that build no longer runs") from None
        with os.fdopen(fd, "w") as fh:
            json.dump(me, fh)
        break
    try:
        yield path
    finally:
        path.unlink(missing_ok=True)
