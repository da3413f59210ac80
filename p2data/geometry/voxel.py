"""Voxel grids on point clouds."""

from __future__ import annotations

import numpy as np

from p2data.geometry import kernels


def voxel_downsample(
    points: np.ndarray, voxel_size_m: float, values: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Replace the points of each occupied voxel by their centroid.

    Voxels are the cells ``floor(p / voxel_size_m)`` of the points' own frame; output rows
    are in ascending voxel order (x, then y, then z), so the result does not depend on the
    input order beyond floating-point summation.

    Args:
        points: (N, 3) float points.
        voxel_size_m: cell edge in metres, > 0.
        values: optional (N, C) per-point values averaged the same way (e.g. colours as
            float); rows with NaN are left out of their voxel's mean (NaN if all are).

    Returns:
        centroids: (V, 3) float64.
        means: (V, C) float64 voxel means of ``values``, or None.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if not voxel_size_m > 0:
        raise ValueError(f"voxel_size_m must be > 0, got {voxel_size_m}")
    if values is not None:
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or len(values) != len(points):
            raise ValueError(f"values must have shape ({len(points)}, C), got {values.shape}")
    if len(points) == 0:
        c = 0 if values is None else values.shape[1]
        return np.zeros((0, 3)), None if values is None else np.zeros((0, c))
    if kernels.enabled():
        return kernels.voxel_downsample(points, voxel_size_m, values)
    return voxel_downsample_numpy(points, voxel_size_m, values)


def voxel_downsample_numpy(points: np.ndarray, voxel_size_m: float, values: np.ndarray | None
                           ) -> tuple[np.ndarray, np.ndarray | None]:
    """The reference of :func:`voxel_downsample` (sort-based), on checked non-empty input."""
    cells = np.floor(points / voxel_size_m).astype(np.int64)
    # One int64 key per cell (21 bits per axis, lexicographic in x, y, z): a 1-D unique is
    # an order of magnitude faster than np.unique(axis=0).
    cells -= cells.min(axis=0)
    span = int(cells.max())
    if span < 1 << 10:
        # 10 bits per axis fit an int32 key, whose unique() is about twice as fast.
        c = cells.astype(np.int32)
        keys = (c[:, 0] << 20) | (c[:, 1] << 10) | c[:, 2]
    elif span < 1 << 21:
        keys = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
    else:
        raise ValueError(f"points span more than {2 ** 21} voxels of {voxel_size_m} m on an axis")
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    n = len(counts)
    centroids = np.stack(
        [np.bincount(inverse, weights=points[:, k], minlength=n) for k in range(3)], axis=1
    ) / counts[:, None]
    if values is None:
        return centroids, None
    ok = np.isfinite(values).all(axis=1)
    n_ok = np.bincount(inverse[ok], minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(inverse[ok], weights=values[ok, k], minlength=n)
                     for k in range(values.shape[1])], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = sums / n_ok[:, None]
    return centroids, means
