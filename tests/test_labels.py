"""The labelling rules (p2data.labels, docs/format.md rules 1-5): each rule on hand-built
cameras and depth maps (kornia's kinds: by hand, step edges, borders, typed empty output,
bad input), and the build's shortcut for own pairs against the rules from scratch."""

from __future__ import annotations

import numpy as np
import pytest

from p2data.config import BuildPairsConfig
from p2data.geometry.camera import intrinsics_matrix
from p2data.geometry.fusion import plane_normals
from p2data.labels import (
    LabelRules,
    Visible,
    facing,
    inside_image,
    label_own,
    label_pair,
    observed_free,
    visible_points,
)

K = intrinsics_matrix(100.0, 100.0, 32.0, 24.0)  # a 64 x 48 camera


def wall(depth_m: float, h: int = 48, w: int = 64) -> np.ndarray:
    return np.full((h, w), depth_m, np.float32)


def points_at(pixels: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Camera-frame points that project onto (u, v) at depth z."""
    return np.stack([(pixels[:, 0] - 32) / 100 * z, (pixels[:, 1] - 24) / 100 * z, z], 1)


def test_visible_points_by_hand_and_the_step_edge():
    # Left half of the image a box at 1 m, right half a wall at 2 m.
    depth = wall(2.0)
    depth[:, :32] = 1.0
    pix = np.array([[10.0, 20], [50, 20], [29.2, 20], [33, 20], [10, 30]])
    z = np.array([1.0, 2.0, 2.0, 2.0, 2.0])
    vis = visible_points(points_at(pix, z), np.eye(4), K, depth, border_px=2,
                         depth_tolerance_m=0.03)
    # Kept: on the box (0), on the wall (1), on the wall beside the edge (3: its 2x2
    # pixels, 33 and 34, hold the wall). Behind the box (2, 4): the depth there says 1 m.
    assert vis.index.tolist() == [0, 1, 3]
    np.testing.assert_allclose(vis.pixel, pix[[0, 1, 3]])
    np.testing.assert_allclose(vis.z, z[[0, 1, 3]])
    np.testing.assert_allclose(vis.depth_residual, 0, atol=1e-6)
    # Two wall points whose nearest pixel (32) holds the wall: at u = 32.4 the 2x2 pixels
    # are 32 and 33 (wall): kept; at u = 31.6 they are 31 (the box, nearer) and 32: rule 3
    # drops it.
    edge = visible_points(points_at(np.array([[32.4, 20], [31.6, 20]]), np.array([2.0, 2.0])),
                          np.eye(4), K, depth, 2, 0.03)
    assert edge.index.tolist() == [0]


def test_visible_points_border_behind_and_invalid_depth():
    depth = wall(2.0)
    depth[5, 40] = 0.0  # a hole
    pix = np.array([[1.0, 20], [2.0, 20], [40, 5], [20, 20]])
    pts = points_at(pix, np.full(4, 2.0))
    pts[3, 2] *= -1  # behind the camera
    vis = visible_points(pts, np.eye(4), K, depth, border_px=2, depth_tolerance_m=0.03)
    assert vis.index.tolist() == [1]  # 0: within the border; 2: no depth; 3: behind
    assert inside_image(np.array([[2.0, 2.0], [61.0, 45.0], [61.5, 20]]), (48, 64),
                        2).tolist() == [True, True, False]


def test_visible_points_empty_input_and_bad_shapes():
    vis = visible_points(np.zeros((0, 3)), np.eye(4), K, wall(2.0), 5, 0.03)
    assert isinstance(vis, Visible) and len(vis) == 0
    assert vis.index.dtype == np.int64 and vis.pixel.shape == (0, 2)
    with pytest.raises(ValueError, match=r"depth_m must have shape \(H, W\)"):
        visible_points(np.zeros((1, 3)), np.eye(4), K, np.zeros((2, 2, 2)), 5, 0.03)
    with pytest.raises(ValueError, match="border_px >= 0"):
        visible_points(np.zeros((1, 3)), np.eye(4), K, wall(2.0), -1, 0.03)
    with pytest.raises(ValueError, match="depth_tolerance_m > 0"):
        visible_points(np.zeros((1, 3)), np.eye(4), K, wall(2.0), 5, 0.0)


def test_label_rules_come_from_the_build_config():
    c = BuildPairsConfig(root="r", scene="s", out_dir="o", border_px=7, min_view_cos=0.5)
    assert LabelRules.from_config(c) == LabelRules(7, 0.03, 0.5, 0.8)


def test_facing_by_hand():
    pts = np.array([[0.0, 0, 2], [0, 0, 2], [0, 0, 2]])
    normals = np.array([[0.0, 0, -1], [0, 0, 1], [1, 0, 0]])  # towards, away, sideways
    np.testing.assert_allclose(facing(pts, normals), [1, -1, 0])
    # Several estimates per point: the smallest cosine counts.
    both = np.stack([normals, np.array([[0.0, 0, -1]] * 3)], axis=1)
    np.testing.assert_allclose(facing(pts, both), [1, -1, 0])


def test_grazing_wall_with_a_tilted_tsdf_normal_fails_the_facing_test():
    # The cause of most wrong TSDF labels, directly: points 2 mm off a wall seen at 80
    # degrees from head-on (true cosine 0.17) land ~1.2 cm along the wall from the pixel's
    # true surface point. A TSDF normal tilted 15 degrees towards the camera faces it at
    # cosine ~0.42 and passes the 0.3 test; the local plane's normal does not, and with
    # both estimates (what build-pairs uses) the points fail.
    a, t = np.radians(80), np.radians(65)
    n = np.array([np.sin(a), 0.0, -np.cos(a)])  # camera at the origin, looking along +z
    along = np.array([np.cos(a), 0.0, np.sin(a)])
    g = np.arange(-0.06, 0.06, 0.015)
    s, y = np.meshgrid(g, g)
    wall = (np.array([0.0, 0, 2.0]) + s.ravel()[:, None] * along
            + y.ravel()[:, None] * np.array([0, 1.0, 0]) + 0.002 * n)
    tilted = np.tile([np.sin(t), 0.0, -np.cos(t)], (len(wall), 1))
    assert facing(wall, tilted).min() > 0.38
    plane = plane_normals(wall, 0.03, tilted)
    np.testing.assert_allclose(facing(wall, plane), np.cos(a), atol=0.03)
    assert facing(wall, np.stack([tilted, plane], axis=1)).max() < 0.3


def test_observed_free_needs_the_depth_camera_to_see_the_line_of_sight():
    # Depth camera 2.5 cm to the right of the colour camera (as a Kinect's), a wall at 3 m
    # measured everywhere except a patch where an object at 1 m returned no depth. A
    # point on the wall behind the object passes the registered-depth test (the registered
    # map holds the wall there) but the depth camera never saw the colour ray's path free.
    K = np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])
    T_depth_color = np.eye(4)
    T_depth_color[0, 3] = -0.025
    depth = np.full((480, 640), 3.0, np.float32)
    # The object: colour pixels u 300..340, v 200..280 at 1 m; in the depth camera it sits
    # 585 * 0.025 / 1 m = 14.6 px to the left (u 285..325). The wall point behind it at
    # colour pixel (338, 240) is at depth pixel 333 (measured: the parallax lets the depth
    # camera see it), but its colour ray at 1 m crosses depth pixel 323, on the object.
    depth[200:281, 285:326] = 0.0
    behind = np.array([[(338 - 320) / 585 * 3.0, 0.0, 3.0]])
    beside = np.array([[(100 - 320) / 585 * 3.0, 0.0, 3.0]])  # colour pixel (100, 240)
    near = np.array([[0.0, 0.0, 0.81]])  # nearer than near_m + tolerance: nothing to check
    outside = np.array([[3.2, 0.0, 3.0]])  # its ray leaves the depth image
    pts = np.concatenate([behind, beside, near, outside])
    ok = observed_free(pts, T_depth_color, K, depth, 0.8, 0.03)
    np.testing.assert_array_equal(ok, [False, True, True, False])
    # With the object's depth measured (nearer than the wall), the line of sight to the
    # wall behind it is blocked, and the point fails too; measured all the way: it passes.
    depth[200:281, 285:326] = 1.0
    assert not observed_free(behind, T_depth_color, K, depth, 0.8, 0.03)[0]
    depth[200:281, 285:326] = 3.0
    assert observed_free(behind, T_depth_color, K, depth, 0.8, 0.03)[0]
    with pytest.raises(ValueError, match="near_m"):
        observed_free(pts, T_depth_color, K, depth, 0.0, 0.03)


@pytest.mark.parametrize("preset", ["p2net", "tsdf"])
def test_own_labels_from_the_colouring_visibility_equal_label_pair(synth_root, preset):
    # Own pairs start from the visibility the colouring computed (no border); the labels
    # must be exactly those label_pair computes from scratch.

    from p2data.stages.pairs import chunks, context

    c = BuildPairsConfig.from_preset(preset, root=synth_root, scene="synth",
                                     out_dir=synth_root / "unused", split="all",
                                     frames_per_fragment=4, frames_per_shard=8)
    ctx = context.open_build(c)
    idx = ctx.scene.frame_indices("seq-01")[:4]
    frames = chunks.read_chunk(ctx, "seq-01", idx, chunks.new_dropped(), [])
    frag = chunks.fuse_fragment(frames, ctx)
    rules = LabelRules.from_config(c)
    for k, fr in enumerate(frames):
        own = label_own(frag.seen[k], frag.points, frag.T_world_fragment, fr, rules)
        ref = label_pair(frag.points.astype(np.float64), frag.T_world_fragment, fr, rules,
                         frag.normals)
        assert len(ref) > 1000
        for name in ("index", "pixel", "z", "depth_residual"):
            np.testing.assert_array_equal(getattr(own, name), getattr(ref, name))
