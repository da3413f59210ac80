"""How a shard stores images and depth: encoded image bytes, depth in the source's units."""

from __future__ import annotations

import cv2
import numpy as np

from p2data.errors import InputError


def encode_png(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> lossless PNG bytes (fast compression level)."""
    image = np.asarray(image, np.uint8)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {image.shape}")
    ok, buf = cv2.imencode(".png", image[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("OpenCV could not encode the image as PNG")
    return buf.tobytes()


def decode_image(data: np.ndarray, label: str) -> np.ndarray:
    """Encoded PNG/JPEG bytes of a shard -> (H, W, 3) uint8 RGB."""
    bgr = cv2.imdecode(np.asarray(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"{label}: the stored image cannot be decoded")
    return np.ascontiguousarray(bgr[..., ::-1])


def depth_to_units(depth_m: np.ndarray, units_per_m: float) -> np.ndarray:
    """(H, W) float metres -> uint16 units (rounded; 0 and out-of-range stay invalid)."""
    u = np.rint(np.asarray(depth_m, np.float64) * units_per_m)
    return np.where((u > 0) & (u <= 65535), u, 0).astype(np.uint16)
