"""Registering a depth map into another camera (e.g. the Kinect's colour camera)."""

from __future__ import annotations

import numpy as np

from p2data.geometry import kernels
from p2data.geometry.camera import backproject_depth, project_points
from p2data.geometry.transforms import transform_points


def register_depth(
    depth_m: np.ndarray,
    K_depth: np.ndarray,
    K_target: np.ndarray,
    T_target_depth: np.ndarray,
    target_shape: tuple[int, int],
    points_depth: np.ndarray | None = None,
) -> np.ndarray:
    """Forward-project a depth map into a target camera with a z-buffer.

    Each valid depth pixel is back-projected, moved into the target camera and splatted
    onto the nearest target pixel; where several land on one pixel the nearest surface wins.
    When the target samples more finely than the source (target focal > source focal, e.g.
    12-Scenes' and ScanNet's 1296x968 colour beside 640x480 depth), a source pixel covers
    a square of ``f_target / f_source`` target pixels: it is splatted onto every target pixel
    whose centre lies in that square, so the registered depth has no holes between
    neighbouring source pixels. Target pixels that receive nothing stay 0 (invalid): no
    hole filling beyond one source pixel's footprint, so no depth is smeared across depth
    discontinuities.

    Args:
        depth_m: (H, W) float depth of the source camera in metres, 0 = invalid.
        K_depth: (3, 3) source intrinsics.
        K_target: (3, 3) target intrinsics.
        T_target_depth: (4, 4) maps source-camera coordinates to target-camera coordinates.
        target_shape: (H_t, W_t) of the target image.
        points_depth: ``backproject_depth(depth_m, K_depth)[0]`` when the caller has it
            already (saves recomputing it).

    Returns:
        (H_t, W_t) float32 depth in metres along the target's optical axis, 0 = invalid.
    """
    h_t, w_t = (int(s) for s in target_shape)
    if points_depth is None:
        points_depth, _ = backproject_depth(depth_m, K_depth)
    out = np.full(h_t * w_t, np.inf, dtype=np.float64)
    ratio = max(K_target[0, 0] / K_depth[0, 0], K_target[1, 1] / K_depth[1, 1])
    if len(points_depth) and kernels.enabled():
        n = 0 if ratio <= 1.0 else int(np.ceil(ratio / 2))
        kernels.splat_min(points_depth, T_target_depth, np.asarray(K_target, np.float64),
                          (h_t, w_t), n, None if ratio <= 1.0 else ratio / 2, out)
    elif len(points_depth):
        points_target = transform_points(T_target_depth, points_depth)
        uv, z = project_points(points_target, K_target)
        if ratio <= 1.0:
            offsets, half = [(0, 0)], None
        else:
            half, n = ratio / 2, int(np.ceil(ratio / 2))
            offsets = [(dy, dx) for dy in range(-n, n + 1) for dx in range(-n, n + 1)]
        parts_idx, parts_z = [], []
        for dy, dx in offsets:
            col = np.rint(uv[:, 0]) + dx
            row = np.rint(uv[:, 1]) + dy
            ok = (z > 0) & (col >= 0) & (col < w_t) & (row >= 0) & (row < h_t)
            if half is not None:
                ok &= (np.abs(col - uv[:, 0]) <= half) & (np.abs(row - uv[:, 1]) <= half)
            parts_idx.append(row[ok].astype(np.int64) * w_t + col[ok].astype(np.int64))
            parts_z.append(z[ok])
        idx, z = np.concatenate(parts_idx), np.concatenate(parts_z)
        # z-buffer: scatter, then re-scatter the points nearer than their pixel's winner
        # until none is left. Same result as np.minimum.at, several times faster since few
        # points share a pixel.
        while len(idx):
            out[idx] = z
            nearer = z < out[idx]
            idx, z = idx[nearer], z[nearer]
    out[~np.isfinite(out)] = 0.0
    return out.reshape(h_t, w_t).astype(np.float32)
