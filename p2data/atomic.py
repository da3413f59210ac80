"""Outputs that are whole or absent: write to a temporary name beside the final one (unique
to this process and call, so two writers of one output never share it), flush it to disk,
rename it over the final name, flush the folder. The one helper every writer uses."""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from p2data.settings import env_choice

#: What temporary names end with (a build removes those a killed run left).
SUFFIX = ".tmp"


def temporary_path(final: str | Path) -> Path:
    """A fresh temporary name beside ``final``: ``.NAME.PID-RANDOM.tmp`` (hidden; keeps
    the final name's suffix before it, so tools that look at suffixes still can)."""
    final = Path(final)
    return final.with_name(f".{final.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}{SUFFIX}")


def remove_stale(folder: str | Path, final_name: str = "") -> list[Path]:
    """Remove the temporary files killed writers left in ``folder``: those of the output
    ``final_name`` only, when given, or every one. Only while holding the lock that every
    writer of them holds (a live writer's temporary file looks the same)."""
    pattern = f".{final_name}.*{SUFFIX}" if final_name else f".*{SUFFIX}"
    stale = sorted(Path(folder).glob(pattern))
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


def flushes() -> bool:
    """Whether a commit flushes to disk: yes, unless ``P2DATA_FSYNC=0`` (for scratch
    outputs that need not survive a power cut, such as the test suite's: a killed process
    leaves the same whole-or-absent files either way, since the rename alone is atomic)."""
    return env_choice("P2DATA_FSYNC", "1", ("1", "0")) == "1"


def _fsync(path: Path) -> None:
    if not flushes():
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit(tmp: Path, final: str | Path) -> Path:
    """Flush ``tmp`` to disk and rename it to ``final`` (then flush the folder, so the
    rename survives a power cut)."""
    final = Path(final)
    _fsync(tmp)
    os.replace(tmp, final)
    _fsync(final.parent)
    return final


@contextmanager
def atomic_path(final: str | Path) -> Iterator[Path]:
    """``with atomic_path(out) as tmp: write(tmp)``: ``out`` appears complete when the block
    ends, or not at all (the temporary file is removed on an error)."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(final)
    try:
        yield tmp
        commit(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, doc, indent: int | None = 1) -> Path:
    """Write ``doc`` as JSON to ``path`` atomically."""
    return write_text(path, json.dumps(doc, indent=indent))
