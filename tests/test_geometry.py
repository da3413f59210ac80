"""Geometry: smoke, shapes, bad input, hand-computed numbers, round trips."""

from __future__ import annotations

import numpy as np
import pytest

from p2data.geometry.camera import backproject_depth, intrinsics_matrix, pixel_rays, project_points
from p2data.geometry.registration import register_depth
from p2data.geometry.transforms import (
    invert_rigid,
    look_at,
    orthonormalize_rotation,
    rigid_error,
    rotation_deviation,
    transform_points,
)

K = intrinsics_matrix(585.0, 585.0, 320.0, 240.0)


def random_rigid(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.normal(size=3)
    return T


def test_invert_rigid_round_trip():
    rng = np.random.default_rng(0)
    T = random_rigid(rng)
    np.testing.assert_allclose(T @ invert_rigid(T), np.eye(4), atol=1e-12)
    batch = np.stack([random_rigid(rng) for _ in range(3)])
    assert invert_rigid(batch).shape == (3, 4, 4)


def test_orthonormalize_recovers_rotation_and_fixes_det():
    rng = np.random.default_rng(1)
    R = random_rigid(rng)[:3, :3]
    noisy = R + 1e-4 * rng.normal(size=(3, 3))
    assert rotation_deviation(noisy) > 1e-5
    fixed = orthonormalize_rotation(noisy)
    assert rotation_deviation(fixed) < 1e-12
    assert np.linalg.det(fixed) == pytest.approx(1.0)
    np.testing.assert_allclose(fixed, R, atol=1e-3)


def test_rigid_error_flags_scale_and_nan():
    T = np.eye(4)
    assert rigid_error(T) == 0
    T2 = T.copy()
    T2[:3, :3] *= 1.1
    assert rigid_error(T2) > 0.1
    T3 = T.copy()
    T3[0, 0] = np.nan
    assert rigid_error(T3) == np.inf


def test_transform_points_hand_case_and_bad_shape():
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(transform_points(T, np.zeros((1, 3))), [[1, 2, 3]])
    with pytest.raises(ValueError, match=r"points_b must have shape \(N, 3\), got \(3,\)"):
        transform_points(T, np.zeros(3))
    with pytest.raises(ValueError, match="T_a_b"):
        transform_points(np.eye(3), np.zeros((1, 3)))


def test_project_hand_computed():
    uv, z = project_points(np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0], [0, 0, -1.0]]), K)
    np.testing.assert_allclose(uv[0], [320, 240])
    np.testing.assert_allclose(uv[1], [320 + 585 * 0.5, 240 - 585 * 0.25])
    assert np.isnan(uv[2]).all() and z[2] == -1


def test_project_backproject_round_trip_gives_pixel_grid():
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.5, 4.0, size=(48, 64)).astype(np.float32)
    depth[5, 7] = 0  # invalid pixels are left out
    pts, pix = backproject_depth(depth, K)
    assert pts.shape == (48 * 64 - 1, 3) and pix.shape == (48 * 64 - 1, 2)
    uv, z = project_points(pts, K)
    np.testing.assert_allclose(uv, pix, atol=1e-9)
    np.testing.assert_allclose(z, depth[pix[:, 1], pix[:, 0]], rtol=1e-6)
    with pytest.raises(ValueError, match="depth_m must be float"):
        backproject_depth(np.zeros((4, 4), np.uint16), K)
    with pytest.raises(ValueError, match=r"K must have shape \(3, 3\)"):
        backproject_depth(depth, np.eye(4))


def test_pixel_rays_parameter_is_z_depth():
    T = look_at(np.array([0, 0, 0.0]), np.array([0, 0, 1.0]), np.array([0, -1.0, 0]))
    rays = pixel_rays(K, T, 480, 640)
    assert rays.shape == (480, 640, 6)
    # The ray through pixel centre (u, v) reaches z = 1 at t = 1, on the pixel's line of sight.
    p = rays[100, 200, :3] + rays[100, 200, 3:]
    cam = transform_points(invert_rigid(T), p[None].astype(np.float64))
    uv, z = project_points(cam, K)
    np.testing.assert_allclose(uv[0], [200, 100], atol=1e-3)
    assert z[0] == pytest.approx(1.0, abs=1e-6)


def test_look_at_is_rigid_and_points_forward():
    T = look_at(np.array([1.0, 2, 3]), np.array([1.0, 5, 3]), np.array([0, 0, 1.0]))
    assert rigid_error(T) < 1e-12
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # image down = world down


def test_register_depth_identity_keeps_depth():
    rng = np.random.default_rng(3)
    depth = rng.uniform(1, 3, size=(30, 40)).astype(np.float32)
    depth[0, 0] = 0
    out = register_depth(depth, K, K, np.eye(4), (30, 40))
    np.testing.assert_allclose(out, depth, rtol=1e-6)


def test_register_depth_nearest_surface_wins_and_holes_stay_invalid():
    Kt = intrinsics_matrix(10.0, 10.0, 5.0, 5.0)
    depth = np.zeros((11, 11), np.float32)
    depth[5, 5] = 2.0  # far point on the optical axis
    depth[5, 6] = 1.0  # near point one pixel to the right
    # Shift the target camera so that both points land on the same target pixel.
    # Near point at x = 0.1 (u=6 at z=1); far at x = 0; moving the camera by +0.1 m along x
    # maps the near one to u = 5 and the far one to u = 5 + 10 * (-0.1 / 2) = 4.5 -> 4 or 5.
    T = np.eye(4)
    T[0, 3] = -0.1
    out = register_depth(depth, Kt, Kt, T, (11, 11))
    assert out[5, 5] == pytest.approx(1.0)  # the nearer surface
    assert (out > 0).sum() == 2 and out[5, 4] == pytest.approx(2.0)
    assert out[0, 0] == 0  # nothing splatted there: stays invalid, no filling


def test_voxel_downsample_centroids_by_hand_and_order_free():
    from p2data.geometry.voxel import voxel_downsample

    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.01, 0.01], [0.12, 0.0, 0.0], [0.0, 0.0, 0.0]])
    cen, mean = voxel_downsample(pts, 0.1, values=np.array([[1.0], [3.0], [5.0], [np.nan]]))
    np.testing.assert_allclose(cen, [[0.04 / 3, 0.02 / 3, 0.02 / 3], [0.12, 0, 0]])
    np.testing.assert_allclose(mean, [[2.0], [5.0]])  # NaN rows left out of the mean
    rng = np.random.default_rng(0)
    big = rng.uniform(0, 20.0, size=(5000, 3))  # > 1024 voxels per axis: the int64 path
    a, _ = voxel_downsample(big, 0.015)
    b, _ = voxel_downsample(big[rng.permutation(5000)], 0.015)
    np.testing.assert_allclose(a, b)
    small = rng.uniform(0, 2.0, size=(5000, 3))
    c, _ = voxel_downsample(small, 0.015)
    assert len(c) <= 5000 and np.all(np.diff(np.floor(c / 0.015) @ [1e8, 1e4, 1]) > 0)
    empty, _ = voxel_downsample(np.zeros((0, 3)), 0.015)
    assert empty.shape == (0, 3)
    with pytest.raises(ValueError, match="voxel_size_m"):
        voxel_downsample(small, 0.0)


def test_in_image_uses_integer_pixel_centres():
    from p2data.geometry.camera import in_image

    uv = np.array([[-0.5, 0.0], [-0.51, 0.0], [639.49, 479.49], [639.5, 0.0], [np.nan, 1.0],
                   [10.0, 10.0]])
    z = np.array([1.0, 1.0, 1.0, 1.0, 1.0, -1.0])
    assert in_image(uv, z, 480, 640).tolist() == [True, False, True, False, False, False]
