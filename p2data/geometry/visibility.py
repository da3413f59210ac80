"""Which points of a cloud a camera sees, and where: the pixel-to-point labels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from p2data.geometry.camera import project_points
from p2data.geometry.transforms import transform_points


@dataclass(frozen=True)
class Visible:
    """Points of a cloud visible in an image.

    Attributes:
        index: (M,) int64 rows of the visible points in the cloud, ascending (each once).
        pixel: (M, 2) float64 sub-pixel (u, v) of their projections.
        z: (M,) float64 their depth in the camera.
        depth_residual: (M,) float64 ``z - depth`` at the nearest pixel.
    """

    index: np.ndarray
    pixel: np.ndarray
    z: np.ndarray
    depth_residual: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    def take(self, keep: np.ndarray) -> Visible:
        """The visible points selected by a boolean mask or index array."""
        return Visible(self.index[keep], self.pixel[keep], self.z[keep],
                       self.depth_residual[keep])


def facing(points_camera: np.ndarray, normals_camera: np.ndarray) -> np.ndarray:
    """Cosine between each point's normal and its direction to the camera centre.

    Args:
        points_camera, normals_camera: (N, 3) in the camera frame (normals of unit length,
            pointing into free space).

    Returns:
        (N,) cosines: 1 seen head-on, 0 at grazing incidence, < 0 a back face.
    """
    dist = np.linalg.norm(points_camera, axis=1)
    return -(normals_camera * points_camera).sum(axis=1) / np.maximum(dist, 1e-12)


def visible_points(
    points_cloud: np.ndarray,
    T_camera_cloud: np.ndarray,
    K: np.ndarray,
    depth_m: np.ndarray,
    border_px: float,
    depth_tolerance_m: float,
) -> Visible:
    """Points of a cloud that a camera with a depth map sees, with their pixels.

    A point is visible when it is in front of the camera, projects inside the image at
    least ``border_px`` from its edge, the depth at its nearest pixel is valid and agrees
    with its z within ``depth_tolerance_m``, and no pixel around the projection (the 2x2
    pixels whose centres surround it) holds a valid depth nearer than ``z -
    depth_tolerance_m``: a point next to an occluding edge is not labelled, since a
    sub-pixel error would put it on the occluder.

    Args:
        points_cloud: (N, 3) points in the cloud's frame.
        T_camera_cloud: (4, 4) cloud-to-camera transform.
        K: (3, 3) camera intrinsics.
        depth_m: (H, W) float depth of this camera in metres, 0 = invalid.
        border_px: margin from the image edge in pixels (>= 0).
        depth_tolerance_m: largest |z - depth| accepted (> 0).

    Returns:
        The visible points (possibly none: typed empty arrays).
    """
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise ValueError(f"depth_m must have shape (H, W), got {depth_m.shape}")
    if border_px < 0 or not depth_tolerance_m > 0:
        raise ValueError(f"need border_px >= 0 and depth_tolerance_m > 0, got {border_px}, "
                         f"{depth_tolerance_m}")
    h, w = depth_m.shape
    pts = transform_points(T_camera_cloud, np.asarray(points_cloud, dtype=np.float64))
    uv, z = project_points(pts, K)
    with np.errstate(invalid="ignore"):
        inside = (
            (z > 0)
            & (uv[:, 0] >= border_px) & (uv[:, 0] <= w - 1 - border_px)
            & (uv[:, 1] >= border_px) & (uv[:, 1] <= h - 1 - border_px)
        )
    idx = np.nonzero(inside)[0]
    uv, z = uv[idx], z[idx]
    col = np.rint(uv[:, 0]).astype(np.int64)
    row = np.rint(uv[:, 1]).astype(np.int64)
    d = depth_m[row, col].astype(np.float64)
    residual = z - d
    ok = (d > 0) & (np.abs(residual) <= depth_tolerance_m)
    # Occluder test on the 2x2 neighbourhood around the sub-pixel projection.
    c0 = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, w - 2)
    r0 = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, h - 2)
    for dr in (0, 1):
        for dc in (0, 1):
            n = depth_m[r0 + dr, c0 + dc].astype(np.float64)
            ok &= ~((n > 0) & (n < z - depth_tolerance_m))
    keep = np.nonzero(ok)[0]
    return Visible(idx[keep], uv[keep], z[keep], residual[keep])
