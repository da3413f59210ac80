"""Decoding the image files of every source, refusing truncated or corrupt ones (OpenCV
alone would return None, or half an image)."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np

from p2data.errors import DatasetError


def _is_png(data: bytes) -> bool:
    return data[:8] == b"\x89PNG\r\n\x1a\n"


def _bad_chunk(data: bytes) -> str | None:
    """The first chunk (type and offset) whose CRC-32 does not match, or whose length runs
    past the file; None when every chunk up to IEND is whole."""
    pos = 8
    while pos + 12 <= len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        end = pos + 12 + n
        if end > len(data):
            return f"at byte {pos} (length {n} past the end)"
        kind = data[pos + 4:pos + 8]
        if zlib.crc32(data[pos + 4:pos + 8 + n]) != struct.unpack(">I", data[end - 4:end])[0]:
            return f"{kind.decode('latin-1')!r} at byte {pos}"
        if kind == b"IEND":
            return None
        pos = end
    return f"at byte {pos} (cut)"


def decode_png(data: bytes, path: str, flags: int) -> np.ndarray:
    """Decode PNG bytes, refusing truncated or corrupt files (OpenCV would return None)."""
    if not _is_png(data):
        raise DatasetError(path, "corrupt_png", "is not a PNG file", "re-download the frame")
    # A complete PNG ends with the IEND chunk; a truncated one may still partly decode.
    if b"IEND" not in data[-16:]:
        raise DatasetError(path, "corrupt_png", "PNG is truncated", "re-download the frame")
    bad = _bad_chunk(data)
    if bad:
        # Checked before libpng sees it: libpng prints its own "libpng error: ..." line to
        # stderr beside ours (bench/faults.py's flipped bytes).
        raise DatasetError(path, "corrupt_png", f"PNG chunk {bad} fails its CRC (the file is "
                           "damaged)", "re-download the frame")
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if img is None:
        raise DatasetError(path, "corrupt_png", "PNG cannot be decoded", "re-download the frame")
    return img


def decode_jpeg(data: bytes, path: str) -> np.ndarray:
    """JPEG bytes -> BGR, refusing truncated or corrupt files."""
    if data[:2] != b"\xff\xd8":
        raise DatasetError(path, "corrupt_jpeg", "is not a JPEG file", "re-download the frame")
    if b"\xff\xd9" not in data[-64:]:
        raise DatasetError(path, "corrupt_jpeg", "JPEG is truncated (no end marker)",
                           "re-download the frame")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(path, "corrupt_jpeg", "JPEG cannot be decoded", "re-download the frame")
    return img
