"""Fusing depth frames into a point-cloud fragment: back-projection or TSDF."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from p2data.geometry.transforms import invert_rigid, transform_points
from p2data.geometry.voxel import voxel_downsample


def _check_inputs(depths: Sequence[np.ndarray], T_fragment_depth: Sequence[np.ndarray]) -> None:
    if len(depths) != len(T_fragment_depth):
        raise ValueError(f"got {len(depths)} depth maps but {len(T_fragment_depth)} poses")
    for i, d in enumerate(depths):
        if np.asarray(d).ndim != 2:
            raise ValueError(f"depths[{i}] must have shape (H, W), got {np.shape(d)}")


def backproject_fuse(
    points_depth: Sequence[np.ndarray],
    T_fragment_depth: Sequence[np.ndarray],
    voxel_size_m: float,
    depth_max_m: float,
) -> np.ndarray:
    """Fuse the back-projected depth of several frames in one frame and voxel-downsample.

    Args:
        points_depth: per frame, (N_i, 3) valid depth pixels back-projected in the depth
            camera (:func:`p2data.geometry.camera.backproject_depth`).
        T_fragment_depth: (4, 4) depth-camera-to-fragment transform of each frame.
        voxel_size_m: voxel edge; each occupied voxel becomes its points' centroid.
        depth_max_m: points deeper than this are ignored.

    Returns:
        (P, 3) float64 points in the fragment frame (P may be 0).
    """
    if len(points_depth) != len(T_fragment_depth):
        raise ValueError(f"got {len(points_depth)} clouds but {len(T_fragment_depth)} poses")
    clouds = []
    for pts, T in zip(points_depth, T_fragment_depth, strict=True):
        pts = np.asarray(pts)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_depth entries must have shape (N, 3), got {pts.shape}")
        clouds.append(transform_points(T, pts[pts[:, 2] <= depth_max_m]))
    if not clouds:
        return np.zeros((0, 3))
    points, _ = voxel_downsample(np.concatenate(clouds), voxel_size_m)
    return points


def tsdf_fuse(
    depths: Sequence[np.ndarray],
    K_depth: np.ndarray,
    T_fragment_depth: Sequence[np.ndarray],
    tsdf_voxel_size_m: float,
    trunc_voxels: float,
    depth_max_m: float,
    voxel_size_m: float,
    min_weight: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Fuse frames in an open3d VoxelBlockGrid and return its surface points and normals.

    (open3d 0.20's legacy ScalableTSDFVolume integrates nothing; the tensor VoxelBlockGrid
    works.) The extracted zero crossings are voxel-downsampled to ``voxel_size_m``; their
    normals (the TSDF gradient, pointing into free space) are averaged the same way.

    Args:
        depths: (H, W) float32 metres, 0 = invalid.
        K_depth: (3, 3) depth intrinsics.
        T_fragment_depth: (4, 4) depth-camera-to-fragment transform of each frame.
        tsdf_voxel_size_m: TSDF voxel edge.
        trunc_voxels: truncation distance in voxels.
        depth_max_m: depth beyond this is not integrated.
        voxel_size_m: final downsampling voxel.
        min_weight: surface voxels observed fewer times are left out.

    Returns:
        (P, 3) float64 points and (P, 3) float64 unit normals, in the fragment frame.
    """
    # Imported here, not at module level: back-projection builds (the default) never need
    # open3d, and its import is 0.6 s of every build-pairs worker's start.
    import open3d as o3d

    _check_inputs(depths, T_fragment_depth)
    device = o3d.core.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3d.core.float32, o3d.core.float32),
        attr_channels=((1,), (1,)),
        voxel_size=tsdf_voxel_size_m,
        block_resolution=8,
        block_count=40000,
        device=device,
    )
    K = o3d.core.Tensor(np.asarray(K_depth, dtype=np.float64))
    for d, T in zip(depths, T_fragment_depth, strict=True):
        depth_img = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(d, np.float32)))
        extrinsic = o3d.core.Tensor(invert_rigid(T))  # fragment -> camera
        blocks = vbg.compute_unique_block_coordinates(
            depth_img, K, extrinsic, 1.0, float(depth_max_m), float(trunc_voxels)
        )
        vbg.integrate(blocks, depth_img, K, extrinsic, 1.0, float(depth_max_m),
                      float(trunc_voxels))
    pcd = vbg.extract_point_cloud(weight_threshold=min_weight)
    if "positions" not in pcd.point or len(pcd.point.positions) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    points, normals = voxel_downsample(pcd.point.positions.numpy().astype(np.float64),
                                       voxel_size_m, pcd.point.normals.numpy())
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return points, normals / np.maximum(length, 1e-12)
