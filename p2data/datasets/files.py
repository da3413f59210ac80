"""A scene's files, from an extracted folder or from the original nested zip download
(the bytes a reader parses; "source" names the datasets, p2data.catalog.READERS).

Both give the same bytes for the same file. :class:`ZipFiles` reads ``<root>/<scene>.zip``
(holding ``<scene>/seq-XX.zip`` and the split files) without extracting anything: a stored
(uncompressed) inner zip is read in place through a window on the outer file, a compressed
one through the outer zip's decompressing stream.
"""

from __future__ import annotations

import io
import os
import re
import struct
import zipfile
import zlib
from pathlib import Path
from typing import Protocol

from p2data.errors import DatasetError

_FRAME_RE = re.compile(r"^frame-(\d{6})\.(color\.png|depth\.png|pose\.txt)$")


class SceneFiles(Protocol):
    """Where the files of one scene come from."""

    def describe(self) -> str:
        """Human-readable location of the scene."""

    def has_sequence(self, sequence: str) -> bool:
        """Whether the sequence exists in this source."""

    def sequence_files(self, sequence: str) -> list[str]:
        """Base names of the frame files present in ``sequence``."""

    def read(self, sequence: str, name: str) -> bytes:
        """Bytes of file ``name`` of ``sequence`` ("" for scene-level files)."""

    def path_of(self, sequence: str, name: str) -> str:
        """Display path of a file, for error messages."""


def parse_frame_name(name: str) -> tuple[int, str] | None:
    """(frame index, kind) of a 7-Scenes frame file name, or None if it is not one."""
    m = _FRAME_RE.match(name)
    return (int(m.group(1)), m.group(2)) if m else None


class FolderFiles:
    """An extracted scene folder ``<root>/<scene>/``."""

    def __init__(self, scene_dir: Path) -> None:
        self.scene_dir = Path(scene_dir)

    def describe(self) -> str:
        return str(self.scene_dir)

    def has_sequence(self, sequence: str) -> bool:
        return (self.scene_dir / sequence).is_dir()

    def sequence_files(self, sequence: str) -> list[str]:
        d = self.scene_dir / sequence
        if not d.is_dir():
            return []
        return sorted(n for n in os.listdir(d) if parse_frame_name(n))

    def path_of(self, sequence: str, name: str) -> str:
        return str(self.scene_dir / sequence / name) if sequence else str(self.scene_dir / name)

    def read(self, sequence: str, name: str) -> bytes:
        path = Path(self.path_of(sequence, name))
        try:
            return path.read_bytes()
        except FileNotFoundError:
            raise DatasetError(
                path, "missing_file", "file is missing", "restore it from the original download"
            ) from None
        except OSError as e:
            raise DatasetError(path, "unreadable_file", f"cannot be read: {e}") from None


class _Window(io.RawIOBase):
    """Read-only, seekable view on bytes [start, start + size) of a file."""

    def __init__(self, path: Path, start: int, size: int) -> None:
        self._f = open(path, "rb")  # noqa: SIM115 - closed in close()
        self._start, self._size, self._pos = start, size, 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = 0) -> int:
        base = {0: 0, 1: self._pos, 2: self._size}[whence]
        self._pos = max(0, base + offset)
        return self._pos

    def readinto(self, b) -> int:
        n = min(len(b), self._size - self._pos)
        if n <= 0:
            return 0
        self._f.seek(self._start + self._pos)
        data = self._f.read(n)
        b[: len(data)] = data
        self._pos += len(data)
        return len(data)

    def close(self) -> None:
        self._f.close()
        super().close()


#: What reading a damaged archive raises: a bad CRC or header (BadZipFile), a corrupt deflate
#: stream (zlib.error: bench/faults.py found it as a traceback), a cut file.
ZIP_ERRORS = (zipfile.BadZipFile, zlib.error, OSError, EOFError)


def _open_zip(path_label: str, fileobj) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(fileobj)
    except ZIP_ERRORS as e:
        raise DatasetError(
            path_label,
            "bad_zip",
            f"is not a readable zip archive ({e})",
            "re-download it, or extract the scene and pass the folder instead",
        ) from None


class ZipFiles:
    """The original download: ``<root>/<scene>.zip`` with ``<scene>/seq-XX.zip`` inside.

    Handles are opened lazily and dropped when pickled, so a source can be sent to worker
    processes.
    """

    def __init__(self, zip_path: Path, scene: str) -> None:
        self.zip_path = Path(zip_path)
        self.scene = scene
        self._outer: zipfile.ZipFile | None = None
        self._inner: dict[str, tuple[zipfile.ZipFile, dict[str, str]]] = {}

    def __getstate__(self) -> dict:
        return {"zip_path": self.zip_path, "scene": self.scene}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["zip_path"], state["scene"])

    def describe(self) -> str:
        return str(self.zip_path)

    @property
    def outer(self) -> zipfile.ZipFile:
        if self._outer is None:
            if not self.zip_path.is_file():
                raise DatasetError(self.zip_path, "missing_file", "archive is missing")
            self._outer = _open_zip(str(self.zip_path), self.zip_path)
        return self._outer

    def _outer_member(self, name: str) -> str | None:
        """Member of the outer zip called ``<scene>/name`` (or ``name`` at top level)."""
        names = set(self.outer.namelist())
        for candidate in (f"{self.scene}/{name}", name):
            if candidate in names:
                return candidate
        return None

    def has_sequence(self, sequence: str) -> bool:
        return self._outer_member(f"{sequence}.zip") is not None

    def _inner_zip(self, sequence: str) -> tuple[zipfile.ZipFile, dict[str, str]]:
        if sequence in self._inner:
            return self._inner[sequence]
        member = self._outer_member(f"{sequence}.zip")
        label = f"{self.zip_path}!{self.scene}/{sequence}.zip"
        if member is None:
            raise DatasetError(label, "missing_file", "sequence archive is missing from the zip")
        info = self.outer.getinfo(member)
        if info.compress_type == zipfile.ZIP_STORED:
            # Find where the member's bytes start: after its local header (30 bytes, name,
            # extra field), whose lengths may differ from the central directory's copy.
            with open(self.zip_path, "rb") as f:
                f.seek(info.header_offset)
                header = f.read(30)
            name_len, extra_len = struct.unpack("<HH", header[26:30])
            start = info.header_offset + 30 + name_len + extra_len
            fileobj = _Window(self.zip_path, start, info.file_size)
        else:
            fileobj = self.outer.open(member)
        inner = _open_zip(label, fileobj)
        # Index by base name: the real archives hold "seq-XX/frame-...", be tolerant of none.
        by_name = {}
        for n in inner.namelist():
            base = n.rsplit("/", 1)[-1]
            if parse_frame_name(base):
                by_name[base] = n
        self._inner[sequence] = (inner, by_name)
        return self._inner[sequence]

    def sequence_files(self, sequence: str) -> list[str]:
        if not self.has_sequence(sequence):
            return []
        return sorted(self._inner_zip(sequence)[1])

    def path_of(self, sequence: str, name: str) -> str:
        if not sequence:
            return f"{self.zip_path}!{self.scene}/{name}"
        return f"{self.zip_path}!{self.scene}/{sequence}.zip!{sequence}/{name}"

    def read(self, sequence: str, name: str) -> bytes:
        label = self.path_of(sequence, name)
        if not sequence:
            member = self._outer_member(name)
            if member is None:
                raise DatasetError(label, "missing_file", "file is missing from the zip")
            try:
                return self.outer.read(member)
            except ZIP_ERRORS as e:
                raise DatasetError(label, "unreadable_file", f"cannot be read from the zip: {e}",
                                   "re-download the scene's zip") from None
        inner, by_name = self._inner_zip(sequence)
        if name not in by_name:
            raise DatasetError(
                label, "missing_file", "file is missing", "restore it from the original download"
            )
        try:
            return inner.read(by_name[name])
        except ZIP_ERRORS as e:
            raise DatasetError(
                label, "unreadable_file", f"cannot be read from the zip: {e}"
            ) from None
