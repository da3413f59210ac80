"""Decoding the image files of every source, refusing truncated or corrupt ones (OpenCV
alone would return None, or half an image)."""

from __future__ import annotations

import cv2
import numpy as np

from p2data.errors import DatasetError


def _is_png(data: bytes) -> bool:
    return data[:8] == b"\x89PNG\r\n\x1a\n"


def decode_png(data: bytes, path: str, flags: int) -> np.ndarray:
    """Decode PNG bytes, refusing truncated or corrupt files (OpenCV would return None)."""
    if not _is_png(data):
        raise DatasetError(path, "corrupt_png", "is not a PNG file", "re-download the frame")
    # A complete PNG ends with the IEND chunk; a truncated one may still partly decode.
    if b"IEND" not in data[-16:]:
        raise DatasetError(path, "corrupt_png", "PNG is truncated", "re-download the frame")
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
