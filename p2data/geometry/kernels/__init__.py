"""Compiled kernels (numba) for build-pairs' hot loops, bit-exact with the numpy code.

Each kernel does what a numpy function in ``p2data.geometry`` / ``p2data.labels`` does, in
one pass over the points and with the same floating-point operations in the same order
(no fast-math, no fused multiply-add), so the shards are byte-identical whichever runs:

- :func:`voxel_downsample` / :func:`fuse_voxels`: voxel grouping with a hash of voxel keys
  instead of a sort (sums in input order, as ``np.bincount``; only the occupied voxels are
  sorted), fused with the depth cut and the rigid transform of every frame (fuse_voxels:
  through a hash of 4 x 4 x 4 bricks of voxels, which neighbouring points share);
- :func:`depth_metres`: a raw uint16 depth image to float32 metres (7-Scenes' reader), and
  :func:`depth_units`: float metres to a shard's uint16 units (each pair's depth);
- :func:`backproject`: valid depth pixels to camera points;
- :func:`splat_min`: the z-buffered splat that registers depth into the colour camera;
- :func:`visible`: rules 1-3 of the labels (inside the image, depth agrees, no occluder);
- :func:`free_rays`: rule 4's line-of-sight samples (each ray stops at its first unseen
  sample); :func:`sight`: rule 4 fused whole (each labelled point moved into the colour
  camera, its ray set up and sampled in one pass, without copies of the points);
- :func:`color_sums`: a frame's colours added to the points it sees (the fragment's
  colours).

The numpy versions stay the reference: ``P2DATA_KERNELS=numpy`` runs them (tests compare
both on random and edge-case input). Compiled code is cached on disk (numba's
``cache=True``: beside this file, or in numba's user cache where that is read-only), so a
machine compiles once; :func:`warm_up` compiles in the main process before workers start.
"""

from __future__ import annotations

import time

import numpy as np

from p2data.geometry.kernels.camera import (
    _backproject_kernel,
    _color_sums_kernel,
    _depth_metres_kernel,
    _depth_units_kernel,
    _free_kernel,
    _sight_kernel,
    _splat_kernel,
    _visible_kernel,
    backproject,
    color_sums,
    depth_metres,
    depth_units,
    free_rays,
    sight,
    splat_min,
    visible,
)
from p2data.geometry.kernels.jit import enabled, mode, numba_version
from p2data.geometry.kernels.voxel import (
    _fuse_kernel,
    _voxel_kernel,
    fuse_voxels,
    voxel_downsample,
)

__all__ = ["backproject", "cached", "color_sums", "depth_metres", "depth_units", "enabled",
           "ensure_compiled", "free_rays",
           "fuse_voxels", "mode", "numba_version", "sight", "splat_min", "visible",
           "voxel_downsample", "warm_up"]

# --- compile once --------------------------------------------------------------------------

def _kernels():
    """The kernels called from Python (their helpers compile into them)."""
    return (_voxel_kernel, _fuse_kernel, _backproject_kernel, _splat_kernel, _visible_kernel,
            _free_kernel, _sight_kernel, _color_sums_kernel, _depth_metres_kernel,
            _depth_units_kernel)


def cached() -> bool:
    """Whether numba's on-disk cache holds every kernel for this source (a quick look at
    its index files, without loading the compiled code)."""
    if not enabled():
        return False
    try:
        # numba's cache index; an index of another source stamp reads as empty.
        return all(len(fn._cache._cache_file._load_index()) for fn in _kernels())
    except Exception:  # another numba version's layout: say no, warm_up() will tell
        return False


def ensure_compiled() -> float:
    """:func:`warm_up` unless the cache is complete already (then nothing is loaded here:
    a process that only writes shards never needs the kernels); returns seconds spent."""
    if not enabled() or cached():
        return 0.0
    return warm_up()


def warm_up() -> float:
    """Compile (or load from the on-disk cache) every kernel for the dtypes builds use;
    returns the seconds it took. Called in the main process before workers start, so a
    machine's first build compiles once and the workers load the cache."""
    if not enabled():
        return 0.0
    t0 = time.perf_counter()
    K = np.array([[500.0, 0, 2.0], [0, 500.0, 2.0], [0, 0, 1]])
    T = np.eye(4)
    for dtype in (np.float32, np.float64):
        depth = np.ones((4, 4), dtype)
        pts, _ = backproject(depth, K)
        visible(pts, T, K, depth, 0.0, 0.01)
        free_rays(np.ones((1, 3)), np.ones(3), np.ones(1), 1.0, np.ones(1, np.int64), depth,
                  0.01)
        for points in (pts, pts.astype(np.float32)):  # own pairs: float32 fragment points
            sight(points, np.arange(len(pts)), T, np.eye(3, 4), depth, 0.1, 0.01)
    splat_min(pts, T, K, (4, 4), 1, 0.6, np.full(16, np.inf))
    depth_metres(np.ones((4, 4), np.uint16), 65535, 1000.0)
    for dtype in (np.float32, np.float64):
        depth_units(np.ones((4, 4), dtype), 1000.0)
    color_sums(np.arange(len(pts)), np.ones((len(pts), 2)), np.zeros((4, 4, 3), np.uint8),
               np.zeros((len(pts), 3)), np.zeros(len(pts)))
    voxel_downsample(pts, 0.1, None)
    voxel_downsample(pts, 0.1, np.ones((len(pts), 3)))
    fuse_voxels([pts], [T], 10.0, 0.1)
    return time.perf_counter() - t0
