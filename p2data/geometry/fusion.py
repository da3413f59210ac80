"""Fusing depth frames into a point-cloud fragment: back-projection or TSDF."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from p2data.geometry import kernels
from p2data.geometry.transforms import invert_rigid, transform_points
from p2data.geometry.voxel import voxel_downsample

#: Most neighbours a local plane is fitted to (a 3 cm ball on a 1.5 cm grid holds ~13-30).
_PLANE_NEIGHBOURS = 32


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
    raw = []
    for pts in points_depth:
        pts = np.asarray(pts)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_depth entries must have shape (N, 3), got {pts.shape}")
        raw.append(pts)
    if not raw or sum(len(p) for p in raw) == 0:
        return np.zeros((0, 3))
    if kernels.enabled() and all(p.dtype == np.float64 for p in raw):
        # Depth cut, transforms and voxel grouping in one compiled pass (bit-exact).
        return kernels.fuse_voxels(raw, T_fragment_depth, depth_max_m, voxel_size_m)
    clouds = [transform_points(T, pts[pts[:, 2] <= depth_max_m])
              for pts, T in zip(raw, T_fragment_depth, strict=True)]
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


def plane_normals(points: np.ndarray, radius_m: float, orient_like: np.ndarray) -> np.ndarray:
    """Unit normal of the plane fitted to each point's neighbours within ``radius_m``.

    The normal is the direction of least variance of the (at most 32 nearest) neighbours,
    signed to agree with ``orient_like``; a point with fewer than 3 neighbours keeps its
    ``orient_like`` row. Used beside the TSDF gradient: near edges and at grazing views the
    gradient can tilt by 10 degrees or more, enough to pass the facing test at grazing
    incidence (docs/benchmarks-history.md, "TSDF labels").

    Args:
        points: (P, 3) points. radius_m: neighbourhood radius (> 0).
        orient_like: (P, 3) unit normals whose side each result takes.

    Returns:
        (P, 3) float64 unit normals.
    """
    # Imported here: back-projection builds never need it (worker start-up, as open3d).
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64)
    orient_like = np.asarray(orient_like, np.float64)
    if not radius_m > 0:
        raise ValueError(f"radius_m must be > 0, got {radius_m}")
    if orient_like.shape != points.shape:
        raise ValueError(f"orient_like must have shape {points.shape}, got {orient_like.shape}")
    if len(points) < 3:
        return orient_like.copy()
    k = min(_PLANE_NEIGHBOURS, len(points))
    dist, nb = cKDTree(points).query(points, k=k, distance_upper_bound=radius_m)
    ok = np.isfinite(dist)
    count = ok.sum(1)
    # Covariance of each neighbourhood, centred on its own mean (rows beyond the radius
    # weigh 0).
    q = points[np.where(ok, nb, 0)] * ok[..., None]
    mean = q.sum(1) / count[:, None]
    cov = (np.einsum("pki,pkj->pij", q, q) / count[:, None, None]
           - mean[:, :, None] * mean[:, None, :])
    _, vec = np.linalg.eigh(cov)
    normal = vec[:, :, 0]
    normal *= np.where((normal * orient_like).sum(1) < 0, -1.0, 1.0)[:, None]
    return np.where((count >= 3)[:, None], normal, orient_like)
