"""The compiled kernels equal the numpy reference bit for bit: random input, empty input,
one point, points on voxel edges, rays leaving the image, depth with holes."""

from __future__ import annotations

import numpy as np
import pytest

from p2data.geometry import kernels
from p2data.geometry.camera import backproject_depth, intrinsics_matrix
from p2data.geometry.fusion import backproject_fuse
from p2data.geometry.registration import register_depth
from p2data.geometry.transforms import invert_rigid, look_at, transform_points
from p2data.geometry.voxel import voxel_downsample
from p2data.labels import observed_free, ray_matrix, visible_points
from p2data.stages.pairs.chunks import point_colors

pytestmark = pytest.mark.skipif(not kernels.enabled(), reason="P2DATA_KERNELS=numpy")


def both(monkeypatch, fn, *args, **kw):
    """fn's result with the kernels, then with the numpy reference."""
    fast = fn(*args, **kw)
    with monkeypatch.context() as m:
        m.setattr(kernels, "enabled", lambda: False)
        ref = fn(*args, **kw)
    return fast, ref


def same(a, b):
    """Equal bit for bit (NaN where NaN), with the same shape and dtype."""
    if isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            same(x, y)
        return
    if a is None or b is None:
        assert a is None and b is None
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype, (a.shape, b.shape, a.dtype, b.dtype)
    assert a.tobytes() == b.tobytes()


def rigid(rng, scale=1.0):
    T = look_at(rng.normal(size=3) * scale, rng.normal(size=3) * scale + 5, np.array([0, -1, 0.]))
    return T


def test_voxel_downsample_random_empty_one_and_edges(monkeypatch):
    rng = np.random.default_rng(0)
    cases = [
        rng.normal(scale=0.7, size=(20000, 3)),
        np.zeros((0, 3)),
        np.array([[0.1, -0.2, 3.0]]),
        # exactly on voxel edges (multiples of the voxel, both signs) and next to them
        np.concatenate([np.arange(-5, 6)[:, None].repeat(3, 1) * 0.015,
                        np.nextafter(np.arange(-5, 6)[:, None].repeat(3, 1) * 0.015, -1)]),
        # many points in few voxels (long sums) and a duplicate-heavy cloud
        rng.integers(0, 3, size=(5000, 3)) * 0.015 + rng.uniform(0, 0.015, size=(5000, 3)),
    ]
    for pts in cases:
        same(*both(monkeypatch, voxel_downsample, pts, 0.015))
        vals = rng.normal(size=(len(pts), 3))
        vals[::7, 1] = np.nan  # rows with NaN leave their voxel's mean
        same(*both(monkeypatch, voxel_downsample, pts, 0.015, vals))
    # the span limit is kept
    far = np.array([[0.0, 0, 0], [2.0 ** 21 * 0.015 + 1, 0, 0]])
    for use in (True, False):
        with monkeypatch.context() as m:
            m.setattr(kernels, "enabled", lambda use=use: use)
            with pytest.raises(ValueError, match="span more than"):
                voxel_downsample(far, 0.015)


def test_hash_grows_past_its_first_size(monkeypatch):
    # More occupied voxels than the first table holds: the rehash keeps every sum.
    pts = np.random.default_rng(1).uniform(-3, 3, size=(300000, 3))
    same(*both(monkeypatch, voxel_downsample, pts, 0.01))


def test_backproject_fuse_equals_reference(monkeypatch):
    rng = np.random.default_rng(2)
    K = intrinsics_matrix(525.0, 525.0, 319.5, 239.5)
    depths = [rng.uniform(0.5, 4.0, size=(48, 64)) for _ in range(3)]
    for d in depths:
        d[rng.random(d.shape) < 0.2] = 0.0
    clouds = [backproject_depth(d, K)[0] for d in depths]
    T = [np.eye(4)] + [rigid(rng) for _ in range(2)]
    same(*both(monkeypatch, backproject_fuse, clouds, T, 0.015, 3.0))
    same(*both(monkeypatch, backproject_fuse, [np.zeros((0, 3))], [np.eye(4)], 0.015, 3.0))
    same(*both(monkeypatch, backproject_fuse, clouds[:1], T[:1], 0.015, 0.1))  # all cut


def test_fuse_packed_keys_grow_and_fall_back_far_from_the_origin(monkeypatch):
    """fuse_voxels' packed-key kernel: voxels, bricks and the bricks' table that grow (300k
    voxels), points on voxel edges, and clouds beyond +-2^20 voxels of the origin, where
    the general kernel takes over (and keeps the span limit)."""
    rng = np.random.default_rng(5)
    T = [np.eye(4), rigid(rng)]
    many = [rng.uniform(-3, 3, size=(150000, 3)) + [0, 0, 3.5] for _ in range(2)]
    same(*both(monkeypatch, backproject_fuse, many, T, 0.01, 6.0))
    edges = np.arange(-5, 6)[:, None].repeat(3, 1) * 0.015 + [0, 0, 1.5]
    same(*both(monkeypatch, backproject_fuse, [edges, np.nextafter(edges, -1)], T, 0.015, 3.0))
    off = np.eye(4)
    off[0, 3] = 2.0 ** 20 * 0.015 + 2.0  # every cell past the packed key's range
    far = [rng.normal(scale=0.5, size=(2000, 3)) + [0, 0, 2.0]]
    same(*both(monkeypatch, backproject_fuse, far, [off], 0.015, 3.0))
    assert len(backproject_fuse(far, [off], 0.015, 3.0)) > 100
    # in range for a whole cloud (bricks and voxels grown), then past it: the general kernel
    same(*both(monkeypatch, backproject_fuse, many[:1] + far, [np.eye(4), off], 0.01, 6.0))
    # bricks on both sides of every axis' zero (negative cells floor to their brick)
    grid = np.stack(np.meshgrid(*[np.arange(-9, 9) * 0.005 + 0.0025] * 3), -1).reshape(-1, 3)
    same(*both(monkeypatch, backproject_fuse, [grid, grid[::-1]], [np.eye(4), T[1]], 0.015,
               3.0))


def test_depth_metres_equals_reference(monkeypatch, real_root):
    """7-Scenes' depth in metres (kernels.depth_metres) equals numpy's where/astype/divide
    bit for bit: random raw values with 0 and 65535 (invalid), and the real stairs frames
    read both ways."""
    rng = np.random.default_rng(8)
    raw = rng.integers(0, 65536, size=(48, 64), dtype=np.uint16)
    raw[rng.random(raw.shape) < 0.2] = 0
    raw[rng.random(raw.shape) < 0.1] = 65535
    valid = (raw != 0) & (raw != 65535)
    out, n = kernels.depth_metres(raw, 65535, 1000.0)
    same(out, np.where(valid, raw.astype(np.float32) / 1000.0, np.float32(0.0)))
    assert n == valid.sum() and kernels.depth_metres(np.zeros((2, 2), np.uint16), 65535,
                                                    1000.0)[1] == 0
    from p2data.datasets.sevenscenes import open_scene

    scene = open_scene(real_root, "stairs")
    for i in scene.frame_indices("seq-02"):
        fast, ref = both(monkeypatch, scene.read_frame, "seq-02", i)
        same(fast.depth_m, ref.depth_m)
        assert fast.depth_m.min() == 0 < fast.depth_m.max()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_depth_units_equals_the_schema_codec(dtype):
    """A pair's depth in the shard's units (kernels.depth_units) equals
    schema.depth_to_units: random depths, 0, negative, NaN, inf, beyond 65.535 m, and
    half-unit values (rounded half to even)."""
    from p2data.schema import depth_to_units

    rng = np.random.default_rng(9)
    d = rng.uniform(-1, 70, size=(48, 64)).astype(dtype)
    d.flat[:8] = [0, np.nan, np.inf, -np.inf, 65.535, 65.5355, 0.0005, 0.0015]
    d[5] = (np.arange(64) + 0.5) / 1000  # half units
    for units in (1000.0, 5000.0):
        same(kernels.depth_units(d, units), depth_to_units(d, units))
    assert (kernels.depth_units(d, 1000.0) == 0).sum() > 8


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_backproject_depth_equals_reference(monkeypatch, dtype):
    rng = np.random.default_rng(3)
    d = rng.uniform(0.3, 5, size=(30, 40)).astype(dtype)
    d[rng.random(d.shape) < 0.3] = 0
    d[0, 0] = np.nan
    K = intrinsics_matrix(300.0, 310.0, 19.5, 14.5)
    same(*both(monkeypatch, backproject_depth, d, K))
    same(*both(monkeypatch, backproject_depth, np.zeros((5, 5), dtype), K))


@pytest.mark.parametrize("K_target", [intrinsics_matrix(520.0, 520.0, 320, 240),  # one pixel
                                      intrinsics_matrix(1170.0, 1170.0, 648, 484)])  # footprint
def test_register_depth_equals_reference(monkeypatch, K_target):
    rng = np.random.default_rng(4)
    K_d = intrinsics_matrix(585.0, 585.0, 320, 240)
    d = rng.uniform(0.4, 4, size=(480, 640)).astype(np.float32)
    d[rng.random(d.shape) < 0.1] = 0
    T = np.eye(4)
    T[:3, 3] = [0.025, 0.002, -0.01]
    shape = (int(2 * K_target[1, 2]), int(2 * K_target[0, 2]))
    same(*both(monkeypatch, register_depth, d, K_d, K_target, T, shape))
    same(*both(monkeypatch, register_depth, np.zeros((4, 4), np.float32), K_d, K_target, T,
               shape))


def test_visible_points_and_observed_free_equal_reference(monkeypatch):
    rng = np.random.default_rng(5)
    K = intrinsics_matrix(525.0, 525.0, 319.5, 239.5)
    depth = rng.uniform(1, 3, size=(480, 640)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.15] = 0
    depth[100:140, 200:260] = 0.8  # an occluder
    pts_cam = backproject_depth(depth, K)[0][::3]
    pts_cam += rng.normal(scale=0.01, size=pts_cam.shape)  # some agree, some do not
    extra = rng.uniform(-3, 3, size=(2000, 3))  # behind, outside, everywhere
    pts = np.concatenate([pts_cam, extra])
    for T in (np.eye(4), rigid(rng, 0.02)):
        for border in (0.0, 10.0):
            f, r = both(monkeypatch, visible_points, pts, T, K, depth, border, 0.02)
            same((f.index, f.pixel, f.z, f.depth_residual),
                 (r.index, r.pixel, r.z, r.depth_residual))
    one = both(monkeypatch, visible_points, pts[:1], np.eye(4), K, depth, 0.0, 0.02)
    same((one[0].index, one[0].pixel), (one[1].index, one[1].pixel))
    T_dc = np.eye(4)
    T_dc[:3, 3] = [-0.025, 0.0, 0.003]
    near = pts[pts[:, 2] > 0]
    same(*both(monkeypatch, observed_free, near, T_dc, K, depth, 0.4, 0.02))
    same(*both(monkeypatch, observed_free, near[:1], T_dc, K, depth, 0.4, 0.02))
    same(*both(monkeypatch, observed_free, np.zeros((0, 3)), T_dc, K, depth, 0.4, 0.02))


def test_fused_line_of_sight_equals_reference(monkeypatch):
    """kernels.sight (rule 4 in one pass over the labelled rows of float32 or float64
    points) equals moving those rows with transform_points and observed_free's numpy
    reference: a wall seen past a box by an offset colour camera (rays refuted midway,
    where the samples' positions matter), points everywhere (behind the camera, rays
    leaving the depth image), nearer than near_m, depth with holes, no rows."""
    rng = np.random.default_rng(6)
    K = intrinsics_matrix(585.0, 585.0, 320.0, 240.0)
    depth = (3.0 + rng.normal(scale=0.003, size=(480, 640))).astype(np.float32)
    depth[150:330, 250:400] = 1.2  # a box in front of the wall
    depth[rng.random(depth.shape) < 0.002] = 0
    T_dc = np.eye(4)  # colour -> depth camera
    T_dc[:3, 3] = [-0.052, 0.001, 0.004]
    T_cd = invert_rigid(T_dc)
    wall = backproject_depth(np.where(depth > 2, depth, 0).astype(np.float32), K)[0][::7]
    cloud = np.concatenate([transform_points(T_cd, wall),  # in the colour camera
                            rng.uniform(-3, 3, size=(3000, 3)),
                            rng.uniform(0.1, 0.45, size=(200, 3))])
    T_cf = np.eye(4)  # a fragment a little off the colour camera
    c, s_ = np.cos(0.02), np.sin(0.02)
    T_cf[:3, :3] = [[c, 0, s_], [0, 1, 0], [-s_, 0, c]]
    T_cf[:3, 3] = [0.01, -0.004, 0.02]
    M = ray_matrix(T_dc, K)
    for T in (np.eye(4), T_cf):
        for points in (cloud.astype(np.float32), cloud):
            for index in (np.arange(len(points)), np.sort(rng.choice(len(points), 500, False)),
                          np.zeros(0, np.int64)):
                fast = kernels.sight(points, index, T, M, depth, 0.4, 0.02)
                with monkeypatch.context() as m:
                    m.setattr(kernels, "enabled", lambda: False)
                    X = transform_points(T, np.asarray(points[index], np.float64))
                    ref = observed_free(X, T_dc, K, depth, 0.4, 0.02)
                same(fast, ref)
                if len(index) > 1000:  # the case has both outcomes
                    assert 0.1 * len(fast) < fast.sum() < 0.9 * len(fast)


def test_point_colors_equal_reference(monkeypatch):
    rng = np.random.default_rng(7)
    K = intrinsics_matrix(525.0, 525.0, 319.5, 239.5)
    frames, seen = [], []
    pts = rng.uniform(-1, 1, size=(4000, 3)) + [0, 0, 2.5]
    for k in range(3):
        depth = np.full((480, 640), 2.5, np.float32)
        vis = visible_points(pts, rigid(rng, 0.05) if k else np.eye(4), K, depth, 0.0, 2.0)
        color = rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
        frames.append(type("F", (), {"color": color[..., ::-1] if k == 1 else color})())
        seen.append(vis)  # the second frame's colours a strided view (BGR to RGB)
    assert all(len(v) for v in seen) and len(seen[0]) < len(pts)
    same(*both(monkeypatch, point_colors, seen, frames, len(pts)))
    same(*both(monkeypatch, point_colors, [], [], 0))


def test_warm_up_compiles_every_kernel_once_per_machine():
    kernels.warm_up()
    compiled = {fn.py_func.__name__: fn.signatures for fn in kernels._kernels()}
    assert all(compiled.values()), compiled  # every kernel compiled (or loaded from cache)
    # the kernels builds call with float32 and float64 depth have both variants
    for name in ("_backproject_kernel", "_visible_kernel", "_free_kernel", "_sight_kernel"):
        assert len(compiled[name]) >= 2, (name, compiled[name])
    # on disk now: a build's main process finds the cache and loads nothing
    assert kernels.cached()
    assert kernels.ensure_compiled() == 0.0
