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


def pixel_to_units(pixel: np.ndarray, units_per_px: float) -> np.ndarray:
    """(M, 2) float (u, v) -> uint16 steps of 1/units_per_px pixel, rounded (version 3's
    corr/pixel_units)."""
    u = np.rint(np.asarray(pixel, np.float64) * units_per_px)
    if u.size and not (np.isfinite(u).all() and u.min() >= 0 and u.max() <= 65535):
        raise ValueError(f"pixel positions outside [0, {65535 / units_per_px}] px cannot be "
                         "stored")
    return u.astype(np.uint16)


def units_to_pixel(units: np.ndarray, units_per_px: float) -> np.ndarray:
    """corr/pixel_units -> (M, 2) float32 pixels (exact: units_per_px is a power of two)."""
    return np.asarray(units, np.float32) / np.float32(units_per_px)


def residual_to_units(residual_m: np.ndarray, units_per_m: float) -> np.ndarray:
    """(M,) float metres -> int16 steps of 1/units_per_m metre, rounded (version 3's
    corr/depth_residual_units)."""
    r = np.rint(np.asarray(residual_m, np.float64) * units_per_m)
    if r.size and not (np.isfinite(r).all() and np.abs(r).max() <= 32767):
        raise ValueError(f"depth residuals beyond +-{32767 / units_per_m} m cannot be stored")
    return r.astype(np.int16)


def units_to_residual(units: np.ndarray, units_per_m: float) -> np.ndarray:
    """corr/depth_residual_units -> (M,) float32 metres (the float32 nearest to each
    step)."""
    return (np.asarray(units, np.float64) / units_per_m).astype(np.float32)
