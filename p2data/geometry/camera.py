"""Pinhole cameras: intrinsics, back-projection, projection, rays.

Pixel (u, v) = (column, row); the centre of pixel (col, row) is at (u, v) = (col, row).
"""

from __future__ import annotations

import numpy as np

from p2data.geometry import kernels
from p2data.geometry.transforms import apply_linear


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def _check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    return K


def _check_depth(depth_m: np.ndarray) -> np.ndarray:
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise ValueError(f"depth_m must have shape (H, W), got {depth_m.shape}")
    if not np.issubdtype(depth_m.dtype, np.floating):
        raise ValueError(f"depth_m must be float metres, got dtype {depth_m.dtype}")
    return depth_m


def backproject_depth(depth_m: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-project the valid pixels of a depth map into the camera frame.

    Args:
        depth_m: (H, W) float depth in metres along the optical axis, 0 = invalid.
        K: (3, 3) intrinsics.

    Returns:
        points: (N, 3) float64 camera coordinates of the N valid pixels (row-major order).
        pixels: (N, 2) int64 (u, v) of those pixels.
    """
    depth_m = _check_depth(depth_m)
    K = _check_K(K)
    if kernels.enabled():
        return kernels.backproject(depth_m, K)
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1), np.stack([u, v], axis=1).astype(np.int64)


def project_points(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points to pixels.

    Args:
        points_cam: (N, 3) points in the camera frame.
        K: (3, 3) intrinsics.

    Returns:
        uv: (N, 2) float64 sub-pixel (u, v); NaN where z <= 0.
        z: (N,) float64 depth along the optical axis.
    """
    points_cam = np.asarray(points_cam, dtype=np.float64)
    if points_cam.ndim != 2 or points_cam.shape[1] != 3:
        raise ValueError(f"points_cam must have shape (N, 3), got {points_cam.shape}")
    K = _check_K(K)
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        safe = np.where(z > 0, z, np.nan)
        u = K[0, 0] * points_cam[:, 0] / safe + K[0, 2]
        v = K[1, 1] * points_cam[:, 1] / safe + K[1, 2]
    return np.stack([u, v], axis=1), z


def in_image(uv: np.ndarray, z: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N,) bool: in front of the camera (z > 0) and inside the image, whose pixels span
    u in [-0.5, W - 0.5), v in [-0.5, H - 0.5) (integer centres).

    Args:
        uv: (N, 2) projections (NaN allowed); z: (N,) depths.
    """
    with np.errstate(invalid="ignore"):
        return (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < width - 0.5) & (
            uv[:, 1] >= -0.5) & (uv[:, 1] < height - 0.5)


def pixel_rays(K: np.ndarray, T_world_camera: np.ndarray, height: int, width: int) -> np.ndarray:
    """Rays through every pixel centre, scaled so that the ray parameter is the z-depth.

    Args:
        K: (3, 3) intrinsics.
        T_world_camera: (4, 4) camera-to-world pose.
        height, width: image size.

    Returns:
        (H, W, 6) float32: world origin (3) and world direction (3) per pixel; a hit at
        parameter t lies at depth z = t in the camera.
    """
    K = _check_K(K)
    T = np.asarray(T_world_camera, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_camera must have shape (4, 4), got {T.shape}")
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    d_cam = np.stack(
        [(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1
    )
    d_world = apply_linear(T[:3, :3], d_cam)
    origin = np.broadcast_to(T[:3, 3], d_world.shape)
    return np.concatenate([origin, d_world], axis=-1).astype(np.float32)
